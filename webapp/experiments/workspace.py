"""`sopra workspace`: the workspace with and without the prismatic joint (paper: +116 %, ×2.2).

Two sample sets, both Monte Carlo over the tip:
- `fk` (the paper's method, the default figure): forward kinematics over each segment's bends
  within the range its chambers reach at their pressure limit against its stiffness, without
  gravity (`control.workspace.kinematic`), the stage uniform over its stroke; the figure is
  the paper's estimator, spherical shells fitted to the samples (`shell_fit`).
- `statics`: the configurations the chamber, PAM and piston pressure limits can hold against
  stiffness and gravity (`control.workspace.statics`), both modes from one sampling
  (`paired_tip_samples`); its figure is voxel occupancy (it measures the sampled set itself).
Each set's volumes by voxel occupancy and by the fitted shells — as a sector over the polar cap
the samples span, and as the paper's full hemisphere with the same radii. The chosen method's
figure is the result's `ratio`; the other's stands beside it. `--out` writes x–z
cross-sections at y = 0 like the paper's figures: of both sets without and with the prismatic
joint, and for 1–4 segments (the chosen method).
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
METHODS = ("fk", "statics")
ESTIMATOR = {"fk": "hemispherical_shell", "statics": "voxel"}
"""The volume each method's figure uses: for the paper's sample set its estimator, a
hemispherical shell fitted to the samples; for the statics set (a thin cap, not a
hemisphere) voxel occupancy, which measures the set itself."""
_SET_KEY = {
    "voxel": "voxel_m3",
    "shell_fit": "shell_fit_m3",
    "hemispherical_shell": "hemisphere_m3",
}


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
    method: str = "statics",
) -> tuple[dict[str, Any], Array, Array | None]:
    """Volumes of one arm by `method`'s sample set, and its samples (locked, with prismatic
    or None)."""
    t0 = time.perf_counter()
    report = lambda done: progress(stage, done, samples)  # noqa: E731
    if method == "fk":
        Q = ws.kinematic_configurations(robot, samples, prismatic, seed)
        with_p = ws.tip_positions(robot, Q) if prismatic else None
        lifted = Q.copy()
        lifted[:, 0] = 0.0  # the same bends, the joint locked at 0
        locked = ws.tip_positions(robot, lifted)
        report(samples)
    elif prismatic:
        pair = ws.paired_tip_samples(robot, samples, seed, workers=workers, progress=report)
        locked, with_p, Q = pair.locked_m, pair.prismatic_m, pair.q
    else:
        rng = np.random.default_rng(seed)
        Q = ws.sample_configurations(robot, samples, False, rng, workers=workers, progress=report)
        locked, with_p = ws.tip_positions(robot, Q), None
    t_sampling = time.perf_counter() - t0
    out: dict[str, Any] = {
        "method": method,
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
    """How the figures relate to the paper's: why the statics set differs from it, and why
    the chosen figure does when it does (by more than 10 %)."""
    parts = []
    ratio = result["ratio"]
    if ratio is not None and abs(ratio - PAPER_RATIO) > 0.1 * PAPER_RATIO:
        parts.append(
            f"The {result['method']} ratio differs from the paper's ×{PAPER_RATIO:.1f} by more "
            "than 10 %. The paper's sampling ranges, joint limits and arm geometry are not "
            "fully published, so its figure cannot be reproduced exactly; the bend ranges here "
            "are derived from the description, and no parameter was tuned toward the figure."
        )
    statics = result["arms"].get("statics")
    statics_ratio = result["methods"].get("statics", {}).get("ratio")
    if statics is not None and statics_ratio is not None:
        shell = statics["without_prismatic"]["shell"]
        bends = ", ".join(f"{b:.2f}" for b in statics["max_bend_rad"])
        thickness_mm = (shell["r_outer_m"] - shell["r_inner_m"]) * 1e3
        parts.append(
            f"The statics set (×{statics_ratio:.2f}) is not the paper's: it holds only the "
            "configurations whose static pressures (stiffness + gravity, published stiffness "
            f"and masses, {result['chamber_limit_pa'] / 1e5:.2g} bar chamber limit) are "
            f"admissible. Gravity limits the bends to [{bends}] rad per segment, so without the "
            f"prismatic joint the tip covers a thin cap (about {thickness_mm:.0f} mm thick, "
            f"{shell['cap_angle_deg']:.0f}° half-angle) rather than a hemispherical shell, and "
            f"the {result['stroke_m'] * 100:.0f} cm stroke adds proportionally more to it."
        )
    if result["segments"] == 1 and ratio is not None:
        parts.append(
            "With one segment the locked tip reaches a surface (2 degrees of freedom): its "
            "volume is zero up to the voxel size, so the ratio has no meaning."
        )
    return " ".join(parts)


def _figures_of(arm: dict[str, Any], method: str, prismatic: bool) -> dict[str, Any]:
    """The volumes and ratio `method`'s estimator gives for one arm's result."""
    estimator = ESTIMATOR[method]
    out: dict[str, Any] = {
        "estimator": estimator,
        "volume_without_m3": arm["without_prismatic"][_SET_KEY[estimator]],
        "volume_with_m3": None,
        "ratio": None,
        "increase_pct": None,
    }
    if prismatic:
        v = arm["volumes"][estimator]
        out.update(volume_with_m3=v["with_m3"], ratio=v["ratio"], increase_pct=v["increase_pct"])
    return out


def run_workspace(
    description: RobotDescription,
    samples: int,
    segments: int | None = None,
    prismatic: bool = True,
    out_dir: Path | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: Progress = lambda _s, _d, _t: None,
    method: str = "fk",
) -> dict[str, Any]:
    """The workspace comparison as a JSON-ready dict (volumes in m³, times in s).

    `method`: whose figure is the result's `ratio` ("fk", the paper's, or "statics"); both
    sample sets are measured, the other's figures under `methods`. `segments`: the arm with
    that many segments (`arm_with_segments`), else the description's. `prismatic=False`: only
    the locked workspace. `out_dir`: also the figures, for which every 1–4 segment arm is
    sampled too (`FIGURE_SAMPLES`, by `method`).
    """
    if samples < MIN_SAMPLES:
        raise ValueError(f"samples must be >= {MIN_SAMPLES}, got {samples}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    t0 = time.perf_counter()
    if segments is not None:
        description = arm_with_segments(description, segments)
    robot = Robot(description)
    arms: dict[str, dict[str, Any]] = {}
    sets: dict[str, tuple[Array, Array | None]] = {}
    for m in sorted(METHODS, key=lambda m: m != method):  # the chosen one first
        stage = f"{description.n_segments} segments, {m}"
        arms[m], locked, with_p = _arm_result(
            robot, samples, prismatic, seed, workers, progress, stage, m
        )
        sets[m] = (locked, with_p)
    arm = arms[method]
    result: dict[str, Any] = {
        "robot": description.name,
        "segments": description.n_segments,
        "samples": samples,
        "seed": seed,
        "prismatic": prismatic,
        "stroke_m": description.prismatic.stroke_m,
        "chamber_limit_pa": min(s.chamber_pressure_limit_pa for s in description.segments),
        "bend_ranges_rad": ws.bend_ranges_rad(description),
        "method": method,
        "paper_method": "fk",
        **_figures_of(arm, method, prismatic),
        "methods": {m: _figures_of(a, m, prismatic) for m, a in arms.items()},
    }
    if prismatic:
        result["volumes"] = arm["volumes"]
    result["paper"] = {
        "ratio": PAPER_RATIO,
        "increase_pct": PAPER_INCREASE_PCT,
        "method": "hemispherical shells fitted to Monte Carlo samples of forward kinematics",
    }
    result["arm"] = arm
    result["arms"] = arms
    result["seconds"] = time.perf_counter() - t0
    result["explanation"] = _explanation(result)
    if out_dir is not None:
        by_segments: dict[str, Any] = {}
        clouds: dict[int, tuple[Array, Array | None]] = {}
        for k in SEGMENT_COUNTS:
            if k == description.n_segments:
                clouds[k] = sets[method]
                by_segments[str(k)] = arm
                continue
            n_k = min(samples, FIGURE_SAMPLES[k])
            other = Robot(arm_with_segments(description, k))
            by_segments[str(k)], lk, wp = _arm_result(
                other, n_k, prismatic, seed, workers, progress, f"{k} segments (figure)", method
            )
            clouds[k] = (lk, wp)
        result["by_segments"] = by_segments
        result["figures"] = [
            str(p)
            for p in (
                *write_figures(out_dir, result, clouds, method),
                *(write_section(out_dir, result, sets[m], m) for m in METHODS if m != method),
            )
        ]
    return result


def _section(points: Array) -> Array:
    """Samples within `SLICE_HALF_WIDTH_M` of y = 0, as (x, z) [cm]."""
    near = np.abs(points[:, 1]) <= SLICE_HALF_WIDTH_M
    return points[near][:, [0, 2]] * 100.0


METHOD_TITLES = {
    "fk": "forward kinematics over the chambers' bend ranges (the paper's set)",
    "statics": "actuator-feasible statics against gravity",
}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_section(
    out_dir: Path, result: dict[str, Any], clouds: tuple[Array, Array | None], method: str
) -> Path:
    """The x–z cross-section at y = 0 (PNG) of one method's samples, without and with the
    prismatic joint: `workspace_xz.png` for the result's method, else `workspace_xz_<m>.png`."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    locked, with_p = clouds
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
    fig.suptitle(f"{METHOD_TITLES[method]}\n{_figure_title(result, method)}", fontsize=9)
    fig.tight_layout()
    name = "workspace_xz.png" if method == result["method"] else f"workspace_xz_{method}.png"
    path = out_dir / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(
    out_dir: Path,
    result: dict[str, Any],
    clouds: dict[int, tuple[Array, Array | None]],
    method: str,
) -> list[Path]:
    """x–z cross-sections at y = 0 (PNG) of `method`'s samples: the chosen arm without / with
    the prismatic joint, and the 1–4 segment arms (as the paper's figures)."""
    paths = [write_section(out_dir, result, clouds[result["segments"]], method)]
    plt = _pyplot()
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
        + f" — {METHOD_TITLES[method]}, model",
        fontsize=9,
    )
    fig.tight_layout()
    path = out_dir / "workspace_segments_xz.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


def _figure_title(result: dict[str, Any], method: str) -> str:
    figures = result["methods"][method]
    name = figures["estimator"].replace("_", " ")
    title = (
        f"{result['segments']} segments, {result['samples']:,} samples; {name} volume "
        f"without {figures['volume_without_m3'] * 1e3:.2f} L"
    )
    if figures["ratio"] is not None:
        title += (
            f", with {figures['volume_with_m3'] * 1e3:.2f} L: ×{figures['ratio']:.2f} "
            f"(paper ×{PAPER_RATIO:.1f})"
        )
    return title


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of a workspace result."""
    method = result["method"]
    bends = ", ".join(f"seg{i} {b:.2f} rad" for i, b in enumerate(result["bend_ranges_rad"], 1))
    lines = [
        f"Workspace (model; {result['segments']} segments, {result['samples']:,} samples per "
        f"mode, seed {result['seed']}, {result['seconds']:.2f} s)",
        f"method {method}: {METHOD_TITLES[method]}",
        f"bend ranges (derived: one chamber at its limit against the stiffness, no gravity): "
        f"{bends}",
        "",
    ]
    if result["ratio"] is None:
        arm = result["arm"]["without_prismatic"]
        lines += [
            "prismatic joint locked at 0 (--no-prismatic):",
            f"  voxel occupancy                   {arm['voxel_m3'] * 1e3:8.3f} L",
            f"  shell fit over the sampled cap    {arm['shell_fit_m3'] * 1e3:8.3f} L",
            f"  hemispherical shell (paper's)     {arm['hemisphere_m3'] * 1e3:8.3f} L",
        ]
    else:
        lines.append(
            f"{'volume (' + method + ')':36} {'without':>9} {'with':>9} {'ratio':>7} "
            f"{'increase':>9}   paper: ×{PAPER_RATIO:.1f}, +{PAPER_INCREASE_PCT:.0f} %"
        )
        names = {
            "voxel": "voxel occupancy",
            "shell_fit": "shell fit over the sampled cap",
            "hemispherical_shell": "hemispherical shell (paper's)",
        }
        for key, label in names.items():
            v = result["volumes"][key]
            if key == result["estimator"]:
                label += " *"
            ratio = "–" if v["ratio"] is None else f"×{v['ratio']:.2f}"
            inc = "–" if v["increase_pct"] is None else f"{v['increase_pct']:+.0f} %"
            lines.append(
                f"{label:36} {v['without_m3'] * 1e3:7.3f} L {v['with_m3'] * 1e3:7.3f} L "
                f"{ratio:>7} {inc:>9}"
            )
        lines.append("  * the figure of this method (the result's ratio)")
        for other, figures in result["methods"].items():
            if other != method and figures["ratio"] is not None:
                lines.append(
                    f"beside it, {other} ({METHOD_TITLES[other]}), by "
                    f"{figures['estimator'].replace('_', ' ')}: ×{figures['ratio']:.2f}"
                )
    if result.get("by_segments"):
        lines += ["", f"by segment count ({method}, {result['estimator'].replace('_', ' ')}):"]
        for n, arm in result["by_segments"].items():
            figures = _figures_of(arm, method, result["prismatic"])
            w = figures["volume_without_m3"] * 1e3
            line = f"  {n} segment(s), {arm['samples']:>9,} samples: without {w:7.3f} L"
            if figures["ratio"] is not None:
                line += f", with {figures['volume_with_m3'] * 1e3:7.3f} L, ×{figures['ratio']:.2f}"
            lines.append(line + f"  ({arm['seconds']:.1f} s)")
    if result.get("figures"):
        lines += ["", "figures: " + ", ".join(result["figures"])]
    if result["explanation"]:
        lines += ["", result["explanation"]]
    return "\n".join(lines)
