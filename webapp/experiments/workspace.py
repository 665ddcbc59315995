"""`sopra workspace`: the workspace with and without the prismatic joint (paper: +116 %, ×2.2).

Monte Carlo samples of the tip over actuator-feasible configurations (`control.workspace`:
static equilibria the chamber, PAM and piston pressure limits can hold against stiffness
and gravity), both modes from one sampling (`paired_tip_samples`). Volumes by voxel
occupancy (the primary figure: it measures the sampled set itself) and by the paper's method,
spherical shells fitted to the samples — as a sector over the polar cap the samples span, and
as the paper's full hemisphere with the same radii. `--out` writes x–z cross-sections at
y = 0 like the paper's figures: without and with the prismatic joint, and for 1–4 segments.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control import workspace as ws
from control.description import RobotDescription
from control.model import Robot

Array = NDArray[np.float64]
Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): samples found so far in a sampling stage."""

PAPER_INCREASE_PCT = 116.0
PAPER_RATIO = 1.0 + PAPER_INCREASE_PCT / 100.0
"""The paper's ×2.2 (+116 %), from hemispherical shells fitted to both workspaces."""
SEGMENT_COUNTS = (1, 2, 3, 4)
FIGURE_SAMPLES = {1: 200_000, 2: 200_000, 3: 50_000, 4: 20_000}
"""Samples per arm in the 1–4 segment figure (capped by --samples): with more segments the
feasible bends fill an ever smaller part of the proposal discs (about 0.1 % for 4)."""
SLICE_HALF_WIDTH_M = 0.003
"""Samples within ±3 mm of y = 0 make a cross-section."""
MIN_SAMPLES = 1000


def arm_with_segments(description: RobotDescription, n_segments: int) -> RobotDescription:
    """The arm with `n_segments` segments: the description's own from the base, then copies of
    its last (tip) segment, each with its connector (as the paper's 1–4 segment figure)."""
    if not 1 <= n_segments <= 4:
        raise ValueError(f"segments must be 1–4, got {n_segments}")
    own = description.segments
    segments = tuple(own[min(i, len(own) - 1)] for i in range(n_segments))
    return dataclasses.replace(description, segments=segments)


def _ratio(without: float, with_: float) -> dict[str, float | None]:
    ratio = with_ / without if without > 0 else None
    return {
        "without_m3": without,
        "with_m3": with_,
        "ratio": ratio,
        "increase_pct": None if ratio is None else 100.0 * (ratio - 1.0),
    }


def _set_volumes(points: Array) -> dict[str, Any]:
    voxel_m = ws.default_voxel_m(points)
    shell = ws.fit_shell(points)
    return {
        "voxel_m3": ws.voxel_volume(points, voxel_m),
        "voxel_edge_m": voxel_m,
        "shell_fit_m3": shell.volume_m3,
        "hemisphere_m3": shell.hemisphere_volume_m3,
        "shell": {
            "centre_z_m": shell.centre_z_m,
            "r_inner_m": shell.r_inner_m,
            "r_outer_m": shell.r_outer_m,
            "cap_angle_deg": math.degrees(shell.cap_angle_rad),
        },
    }


def _arm_result(
    robot: Robot,
    samples: int,
    prismatic: bool,
    seed: int,
    workers: int,
    progress: Progress,
    stage: str,
) -> tuple[dict[str, Any], Array, Array | None]:
    """Volumes of one arm, and its samples (locked, with prismatic or None)."""
    t0 = time.perf_counter()
    report = lambda done: progress(stage, done, samples)  # noqa: E731
    if prismatic:
        pair = ws.paired_tip_samples(robot, samples, seed, workers=workers, progress=report)
        locked, with_p, Q = pair.locked_m, pair.prismatic_m, pair.q
    else:
        rng = np.random.default_rng(seed)
        Q = ws.sample_configurations(robot, samples, False, rng, workers=workers, progress=report)
        locked, with_p = ws.tip_positions(robot, Q), None
    t_sampling = time.perf_counter() - t0
    out: dict[str, Any] = {
        "segments": robot.description.n_segments,
        "samples": samples,
        "without_prismatic": _set_volumes(locked),
        "max_bend_rad": [float(x) for x in np.hypot(Q[:, 1::2], Q[:, 2::2]).max(axis=0)],
    }
    if with_p is not None:
        out["with_prismatic"] = _set_volumes(with_p)
        w, p = out["without_prismatic"], out["with_prismatic"]
        out["volumes"] = {
            "voxel": _ratio(w["voxel_m3"], p["voxel_m3"]),
            "shell_fit": _ratio(w["shell_fit_m3"], p["shell_fit_m3"]),
            "hemispherical_shell": _ratio(w["hemisphere_m3"], p["hemisphere_m3"]),
        }
    out["seconds_sampling"] = t_sampling
    out["seconds"] = time.perf_counter() - t0
    return out, locked, with_p


def _explanation(result: dict[str, Any]) -> str:
    """Why our ratio differs from the paper's (empty when it does not, by more than 10 %)."""
    ratio = result["ratio"]
    if ratio is None or abs(ratio - PAPER_RATIO) <= 0.1 * PAPER_RATIO:
        return ""
    shell = result["arm"]["without_prismatic"]["shell"]
    bends = ", ".join(f"{b:.2f}" for b in result["arm"]["max_bend_rad"])
    thickness_mm = (shell["r_outer_m"] - shell["r_inner_m"]) * 1e3
    text = (
        f"The ratio differs from the paper's ×{PAPER_RATIO:.1f}. The paper's sampling ranges, "
        "joint limits and arm geometry are not fully published, so its figure cannot be "
        "reproduced exactly; and this set is not bare forward kinematics: it holds only the "
        "configurations whose static pressures (stiffness + gravity, published stiffness and "
        f"masses, {result['chamber_limit_pa'] / 1e5:.2g} bar chamber limit) are admissible. "
        "Gravity limits the bends to "
        f"[{bends}] rad per segment, so without the prismatic joint the tip covers a thin cap "
        f"(about {thickness_mm:.0f} mm thick, {shell['cap_angle_deg']:.0f}° half-angle) rather "
        f"than a hemispherical shell, and the {result['stroke_m'] * 100:.0f} cm stroke adds "
        "proportionally more to it. No parameter was tuned toward the paper's figure."
    )
    if result["segments"] == 1:
        text += (
            " With one segment the locked tip reaches a surface (2 degrees of freedom): its "
            "volume is zero up to the voxel size, so the ratio has no meaning."
        )
    return text


def run_workspace(
    description: RobotDescription,
    samples: int,
    segments: int | None = None,
    prismatic: bool = True,
    out_dir: Path | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: Progress = lambda _s, _d, _t: None,
) -> dict[str, Any]:
    """The workspace comparison as a JSON-ready dict (volumes in m³, times in s).

    `segments`: the arm with that many segments (`arm_with_segments`), else the description's.
    `prismatic=False`: only the locked workspace. `out_dir`: also the figures, for which every
    1–4 segment arm is sampled too (`FIGURE_SAMPLES`).
    """
    if samples < MIN_SAMPLES:
        raise ValueError(f"samples must be >= {MIN_SAMPLES}, got {samples}")
    t0 = time.perf_counter()
    if segments is not None:
        description = arm_with_segments(description, segments)
    robot = Robot(description)
    arm, locked, with_p = _arm_result(
        robot, samples, prismatic, seed, workers, progress, f"{description.n_segments} segments"
    )
    result: dict[str, Any] = {
        "robot": description.name,
        "segments": description.n_segments,
        "samples": samples,
        "seed": seed,
        "prismatic": prismatic,
        "stroke_m": description.prismatic.stroke_m,
        "chamber_limit_pa": min(s.chamber_pressure_limit_pa for s in description.segments),
        "method": "voxel",
        "paper_method": "shell_fit",
        "volume_without_m3": arm["without_prismatic"]["voxel_m3"],
        "volume_with_m3": None,
        "ratio": None,
        "increase_pct": None,
    }
    if prismatic:
        voxel = arm["volumes"]["voxel"]
        result.update(
            volume_with_m3=voxel["with_m3"],
            ratio=voxel["ratio"],
            increase_pct=voxel["increase_pct"],
            volumes=arm["volumes"],
        )
    result["paper"] = {
        "ratio": PAPER_RATIO,
        "increase_pct": PAPER_INCREASE_PCT,
        "method": "hemispherical shells fitted to Monte Carlo samples of forward kinematics",
    }
    result["arm"] = arm
    result["seconds"] = time.perf_counter() - t0
    result["explanation"] = _explanation(result)
    if out_dir is not None:
        by_segments: dict[str, Any] = {}
        clouds: dict[int, tuple[Array, Array | None]] = {}
        for k in SEGMENT_COUNTS:
            if k == description.n_segments:
                clouds[k] = (locked, with_p)
                by_segments[str(k)] = arm
                continue
            n_k = min(samples, FIGURE_SAMPLES[k])
            other = Robot(arm_with_segments(description, k))
            by_segments[str(k)], lk, wp = _arm_result(
                other, n_k, prismatic, seed, workers, progress, f"{k} segments (figure)"
            )
            clouds[k] = (lk, wp)
        result["by_segments"] = by_segments
        result["figures"] = [str(p) for p in write_figures(out_dir, result, clouds)]
    return result


def _section(points: Array) -> Array:
    """Samples within `SLICE_HALF_WIDTH_M` of y = 0, as (x, z) [cm]."""
    near = np.abs(points[:, 1]) <= SLICE_HALF_WIDTH_M
    return points[near][:, [0, 2]] * 100.0


def write_figures(
    out_dir: Path, result: dict[str, Any], clouds: dict[int, tuple[Array, Array | None]]
) -> list[Path]:
    """x–z cross-sections at y = 0 (PNG): the chosen arm without / with the prismatic joint,
    and the 1–4 segment arms (as the paper's figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    k = result["segments"]
    locked, with_p = clouds[k]
    panels = [("without prismatic joint", locked, "C0")]
    if with_p is not None:
        panels.append(("with prismatic joint", with_p, "C1"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 5.0), squeeze=False)
    for ax, (title, points, colour) in zip(axes[0], panels, strict=True):
        xz = _section(points)
        ax.scatter(xz[:, 0], xz[:, 1], s=0.3, c=colour, alpha=0.5, linewidths=0)
        ax.set_title(title)
        ax.set_xlabel("x [cm]")
        ax.set_ylabel("z [cm]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    if with_p is not None:
        y_lo = min(a.get_ylim()[0] for a in axes[0])
        for a in axes[0]:
            a.set_ylim(y_lo, 2.0)
    fig.suptitle(_figure_title(result), fontsize=9)
    fig.tight_layout()
    path = out_dir / "workspace_xz.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)

    fig, axes = plt.subplots(1, len(SEGMENT_COUNTS), figsize=(16, 4.8), sharey=True)
    for ax, n in zip(axes, SEGMENT_COUNTS, strict=True):
        locked, with_p = clouds[n]
        if with_p is not None:
            xz = _section(with_p)
            ax.scatter(xz[:, 0], xz[:, 1], s=0.3, c="C1", alpha=0.3, linewidths=0)
        xz = _section(locked)
        ax.scatter(xz[:, 0], xz[:, 1], s=0.3, c="C0", alpha=0.6, linewidths=0)
        ax.set_title(f"{n} segment{'s' if n > 1 else ''}")
        ax.set_xlabel("x [cm]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("z [cm]")
    fig.suptitle(
        "x–z cross-sections at y = 0 (blue: prismatic joint locked at 0"
        + (", orange: with it)" if result["prismatic"] else ")")
        + " — actuator-feasible statics, simulation",
        fontsize=9,
    )
    fig.tight_layout()
    path = out_dir / "workspace_segments_xz.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


def _figure_title(result: dict[str, Any]) -> str:
    title = (
        f"{result['segments']} segments, {result['samples']:,} samples; "
        f"voxel volume without {result['volume_without_m3'] * 1e3:.2f} L"
    )
    if result["ratio"] is not None:
        title += (
            f", with {result['volume_with_m3'] * 1e3:.2f} L: ×{result['ratio']:.2f} "
            f"(paper ×{PAPER_RATIO:.1f})"
        )
    return title


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of a workspace result."""
    lines = [
        f"Workspace (SIMULATION model; {result['segments']} segments, "
        f"{result['samples']:,} samples per mode, seed {result['seed']}, "
        f"{result['seconds']:.2f} s)",
        "",
    ]
    if result["ratio"] is None:
        arm = result["arm"]["without_prismatic"]
        lines += [
            "prismatic joint locked at 0 (--no-prismatic):",
            f"  voxel occupancy             {arm['voxel_m3'] * 1e3:8.3f} L",
            f"  shell fit (paper's method)  {arm['shell_fit_m3'] * 1e3:8.3f} L",
            f"  full hemispherical shell    {arm['hemisphere_m3'] * 1e3:8.3f} L",
        ]
    else:
        lines.append(
            f"{'method':36} {'without':>9} {'with':>9} {'ratio':>7} {'increase':>9}"
            f"   paper: ×{PAPER_RATIO:.1f}, +{PAPER_INCREASE_PCT:.0f} %"
        )
        names = {
            "voxel": "voxel occupancy (primary)",
            "shell_fit": "shell fit (paper's method)",
            "hemispherical_shell": "  same radii, full hemisphere",
        }
        for key, label in names.items():
            v = result["volumes"][key]
            ratio = "–" if v["ratio"] is None else f"×{v['ratio']:.2f}"
            inc = "–" if v["increase_pct"] is None else f"{v['increase_pct']:+.0f} %"
            lines.append(
                f"{label:36} {v['without_m3'] * 1e3:7.3f} L {v['with_m3'] * 1e3:7.3f} L "
                f"{ratio:>7} {inc:>9}"
            )
    if result.get("by_segments"):
        lines += ["", "by segment count (voxel occupancy):"]
        for n, arm in result["by_segments"].items():
            w = arm["without_prismatic"]["voxel_m3"] * 1e3
            line = f"  {n} segment(s), {arm['samples']:>9,} samples: without {w:7.3f} L"
            if "volumes" in arm:
                v = arm["volumes"]["voxel"]
                ratio = "–" if v["ratio"] is None else f"×{v['ratio']:.2f}"
                line += f", with {v['with_m3'] * 1e3:7.3f} L, {ratio}"
            lines.append(line + f"  ({arm['seconds']:.1f} s)")
    if result.get("figures"):
        lines += ["", "figures: " + ", ".join(result["figures"])]
    if result["explanation"]:
        lines += ["", result["explanation"]]
    return "\n".join(lines)
