"""`sopra experiment all`: every experiment, one Markdown report beside the paper's numbers.

Runs the workspace analysis (when `webapp.experiments.workspace` is available), tracking
(lockstep), payload and the pick tasks (through Zenoh, real time) on both plants (pcc and
rod), and lateral, writes their PNGs
into the output directory and `report.md` (plus `results.json`) there. An experiment that
raises is reported with its error and the others still run. `quick` shrinks every size
(one tracking shape, one task run, shorter circles, fewer workspace samples) for a smoke run.
"""

from __future__ import annotations

import dataclasses
import json
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from control.description import RobotDescription
from hw.sim.config import PlantConfig
from webapp.experiments.lateral import CASES, run_lateral
from webapp.experiments.payload import max_payload
from webapp.experiments.plant_summary import plant_lines
from webapp.experiments.tasks import run_tasks
from webapp.experiments.tracking import run_tracking

Progress = Callable[[str], None]
PAPER_WORKSPACE_INCREASE_PCT = 116.0
PAPER_TASK_SUCCESSES = "10/10"
WORKSPACE_SAMPLES = 1_000_000
WORKSPACE_SAMPLES_QUICK = 5000
ROD_PLANT = PlantConfig(arm_model="rod")
PLANTS = (("pcc plant", ""), ("rod plant", "_rod"))
"""Report labels of the two plants and the suffixes of their results' keys."""


def _workspace(
    description: RobotDescription, out_dir: Path, quick: bool, seed: int, progress: Progress
) -> dict[str, Any]:
    """`webapp.experiments.workspace.run_workspace` with its figures, if that module exists."""
    try:
        from webapp.experiments.workspace import run_workspace
    except ImportError as exc:
        return {"missing": f"webapp.experiments.workspace is not importable ({exc})"}

    def report(stage: str, done: int, total: int) -> None:
        if done >= total:
            progress(f"  {stage}: {total:,} samples")

    samples = WORKSPACE_SAMPLES_QUICK if quick else WORKSPACE_SAMPLES
    return dict(run_workspace(description, samples, out_dir=out_dir, seed=seed, progress=report))


def run_all(
    description: RobotDescription,
    out_dir: Path,
    *,
    quick: bool = False,
    runs: int | None = None,
    seed: int = 0,
    progress: Progress = lambda _m: None,
    config_path: str | None = None,
) -> dict[str, Any]:
    """Every experiment; writes `out_dir/report.md` and `results.json`; returns the results."""

    out_dir.mkdir(parents=True, exist_ok=True)
    runs = runs if runs is not None else (1 if quick else 10)
    steps: list[tuple[str, Callable[[], dict[str, Any]]]] = [
        ("workspace", lambda: _workspace(description, out_dir, quick, seed, progress))
    ]
    # Tracking, payload and tasks on both plants: the pcc plant shares the controller's
    # constant-curvature assumption, the rod plant does not (docs/simulation.md).
    for suffix, plant in (("", PlantConfig()), ("_rod", ROD_PLANT)):
        steps += [
            (
                f"tracking{suffix}",
                lambda plant=plant: run_tracking(
                    description,
                    shapes=["circle"] if quick else None,
                    out_dir=out_dir,
                    progress=progress,
                    config_path=config_path,
                    plant=plant,
                ),
            ),
            (
                f"payload{suffix}",
                lambda plant=plant: max_payload(
                    description, plant, resolution_kg=0.02 if quick else 0.005, progress=progress
                ),
            ),
            (
                f"tasks{suffix}",
                lambda plant=plant: run_tasks(
                    description, runs=runs, seed=seed, progress=progress, plant=plant
                ),
            ),
        ]
    steps += [
        (
            "lateral",
            lambda: run_lateral(
                description, duration_s=6.0 if quick else 12.0, out_dir=out_dir, progress=progress
            ),
        ),
    ]
    results: dict[str, Any] = {
        "simulation": True,
        "quick": quick,
        "plant": dataclasses.asdict(PlantConfig()),
        "seconds": {},
        "errors": {},
    }
    for name, step in steps:
        progress(f"[{name}]")
        t0 = time.monotonic()
        try:
            results[name] = step()
        except Exception as exc:  # one broken experiment must not hide the others
            results[name] = {"error": f"{exc!r}"}
            results["errors"][name] = traceback.format_exc()
            progress(f"  {name} failed: {exc!r}")
        results["seconds"][name] = time.monotonic() - t0
    report = out_dir / "report.md"
    report.write_text(render_markdown(results, out_dir))
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=str))
    results["report"] = str(report)
    progress(f"wrote {report}")
    return results


def _pct(v: float) -> str:
    return f"{v:+.0f} %"


def _cm(v: float) -> str:
    return f"{v * 100:.2f} cm"


def _section_workspace(r: dict[str, Any]) -> list[str]:
    lines = ["## Workspace (task-space volume, model only)", ""]
    if "missing" in r or "error" in r:
        return [*lines, f"Not run: {r.get('missing') or r.get('error')}", ""]
    paper = r.get("paper", {})
    ratio = paper.get("ratio", 1.0 + PAPER_WORKSPACE_INCREASE_PCT / 100.0)
    increase = paper.get("increase_pct", PAPER_WORKSPACE_INCREASE_PCT)
    lines += [
        "| method | without prismatic | with prismatic | ratio | increase |",
        "|---|---|---|---|---|",
        f"| paper: {paper.get('method', 'fitted hemispherical shells')} | — | — | "
        f"×{ratio:.2f} | +{increase:.0f} % |",
    ]
    volumes = r.get("volumes") or {
        r.get("estimator", "voxel"): {
            "without_m3": r["volume_without_m3"],
            "with_m3": r["volume_with_m3"],
            "ratio": r["ratio"],
            "increase_pct": r["increase_pct"],
        }
    }
    method = r.get("method", "statics")
    for estimator, v in volumes.items():
        primary = " (the figure)" if estimator == r.get("estimator") else ""
        ratio_s = "–" if v.get("ratio") is None else f"×{v['ratio']:.2f}"
        inc_s = "–" if v.get("increase_pct") is None else _pct(v["increase_pct"])
        lines.append(
            f"| ours, {method}: {estimator}{primary} | {v['without_m3'] * 1e3:.3f} L | "
            f"{v['with_m3'] * 1e3:.3f} L | {ratio_s} | {inc_s} |"
        )
    for other, figures in r.get("methods", {}).items():
        if other == method or figures.get("ratio") is None:
            continue
        lines.append(
            f"| ours, {other}: {figures['estimator']} (beside) | "
            f"{figures['volume_without_m3'] * 1e3:.3f} L | {figures['volume_with_m3'] * 1e3:.3f} L"
            f" | ×{figures['ratio']:.2f} | {_pct(figures['increase_pct'])} |"
        )
    lines += [
        "",
        f"{r.get('samples', '?'):,} samples per mode, seed {r.get('seed', '?')}, "
        f"{r.get('seconds', float('nan')):.1f} s. The workspace is the model's, not the "
        "plant's: fk is forward kinematics over the bends the chambers reach without gravity "
        "(the paper's method; bend ranges "
        + ", ".join(f"{b:.2f}" for b in r.get("bend_ranges_rad", []))
        + " rad, derived from the description), statics the configurations the pressure "
        "limits hold against gravity.",
    ]
    if r.get("explanation"):
        lines += ["", str(r["explanation"])]
    return [*lines, ""]


def _per_plant(
    results: dict[str, Any], experiment: str, names: tuple[str, ...], failed: list[str]
) -> Iterator[tuple[str, str, dict[str, Any], dict[str, Any]]]:
    """(name, plant label, its result, its locked-joint result) for each name on each plant
    that ran `experiment`; a plant's failure goes to `failed` instead."""
    for name in names:
        for label, suffix in PLANTS:
            r = results.get(f"{experiment}{suffix}", {"error": "not run"})
            if "error" in r:
                failed.append(f"{r['error']} ({label})")
            elif name in r:
                yield name, label, r[name], r.get("without_prismatic", {}).get(name, {})


def _section_tracking(results: dict[str, Any]) -> list[str]:
    r = results.get("tracking", {"error": "not run"})
    lines = [f"## Trajectory tracking ({r.get('mode', '')})", ""]
    lines += [
        "| shape | plant | paper mean (hw) | ours mean | ours max | locked joint: mean | max |",
        "|---|---|---|---|---|---|---|",
    ]
    failed: list[str] = []
    for name, label, e, lk in _per_plant(results, "tracking", ("helix", "circle", "line"), failed):
        lines.append(
            f"| {name} | {label} | {_cm(e['paper_mean_tip_error_m'])} | "
            f"{_cm(e['mean_tip_error_m'])} | {_cm(e['max_tip_error_m'])} | "
            f"{_cm(lk.get('mean_tip_error_m', float('nan')))} | "
            f"{_cm(lk.get('max_tip_error_m', float('nan')))} |"
        )
    lines += [
        "",
        "The pcc plant is the controller's own constant-curvature model with scaled "
        "parameters, so the controller never meets the shape error the paper blames for its "
        "figures; its errors are optimistic. The rod plant discretizes each segment into "
        f"{ROD_PLANT.rod_links} rigid links on elastic bending joints: under gravity the "
        "links near a segment's base, which carry the weight below them, bend less than those "
        "near its end, so the mocap's segment ends have a residual against the estimator's "
        "constant-curvature fit and the controller's model is wrong in the way the paper's was.",
    ]
    for failure in dict.fromkeys(failed):
        lines += ["", f"Failed: {failure}"]
    return [*lines, ""]


def _section_payload(results: dict[str, Any]) -> list[str]:
    lines = ["## Payload", "", "| | plant | paper (hw) | ours |", "|---|---|---|---|"]
    criterion = ""
    for label, suffix in PLANTS:
        r = results.get(f"payload{suffix}", {"error": "not run"})
        if "error" in r:
            lines.append(f"| largest payload | {label} | 200 g | failed: {r['error']} |")
            continue
        criterion = r.get("criterion", r.get("note", ""))
        lines.append(
            f"| largest payload, joint still fully contracts | {label} | 200 g (SoPrA alone: "
            f"75 g) | {r['max_payload_kg'] * 1e3:.0f} g "
            f"(±{r.get('resolution_kg', 0) * 1e3:.0f} g) |"
        )
    return [*lines, "", f"Criterion: {criterion}.", ""]


def _section_tasks(results: dict[str, Any]) -> list[str]:
    first = results.get("tasks", {})
    lines = [f"## Pick tasks ({first.get('mode', '')})", ""]
    lines += [
        "| task | plant | paper (hw) | ours, with prismatic | ours, joint locked contracted |",
        "|---|---|---|---|---|",
    ]
    failed: list[str] = []
    reasons = []
    names = ("pick_place_table", "pick_from_container")
    for name, label, e, lk in _per_plant(results, "tasks", names, failed):
        lines.append(
            f"| {name}: {e.get('task', '')} | {label} | {PAPER_TASK_SUCCESSES} | "
            f"{e['successes']}/{e['runs']} | {lk.get('successes', 0)}/{lk.get('runs', 0)} |"
        )
        for kind, entry in (("with prismatic", e), ("locked", lk)):
            for reason, n in entry.get("failure_reasons", {}).items():
                reasons.append(f"- {name}, {label}, {kind}, {n}×: {reason}")
    reasons += [f"- failed: {failure}" for failure in failed]
    lines += [
        "",
        f"Success judged from the object's pose in the plant (inside the target roll, or within "
        f"{first.get('place_tolerance_m', 0.02) * 100:.0f} cm of the place point on the "
        f"table); object start varied by up to {first.get('start_jitter_m', 0) * 1e3:.0f} mm "
        f"(seed {first.get('seed')}). The paper reports no runs without the joint.",
    ]
    if reasons:
        lines += ["", "Failures:", *dict.fromkeys(reasons)]
    return [*lines, ""]


def _section_lateral(r: dict[str, Any]) -> list[str]:

    lines = [f"## Lateral stiffness ({r.get('mode', '')})", ""]
    if "error" in r:
        return [*lines, f"Failed: {r['error']}", ""]
    lines += [
        "| case | stage lateral max / rms | shaft lateral force max | shaft moment at mount "
        "max / rms | base push · tip reference (cos) | tip error mean / max |",
        "|---|---|---|---|---|---|",
    ]
    for case in CASES:
        c = r[case]
        d, f, m = (
            c["stage_lateral_displacement_mm"],
            c["shaft_lateral_force_n"],
            c["shaft_moment_at_mount_nm"],
        )
        lines.append(
            f"| {case} | {d['max']:.2f} / {d['rms']:.2f} mm | {f['max'] * 1e3:.0f} mN | "
            f"{m['max'] * 1e3:.1f} / {m['rms'] * 1e3:.1f} N·mm | "
            f"{c['base_push_vs_tip_reference_cos_mean']:.2f} | "
            f"{c['mean_tip_error_m'] * 1e3:.1f} / {c['max_tip_error_m'] * 1e3:.1f} mm |"
        )
    lines += [
        "",
        f"Paper (hardware): {r['paper']}.",
        f"Plant: {r['plant_shaft']} — so the stage cannot move laterally here; the loads the "
        "shaft must resist are reported instead, and their direction follows the tip reference "
        "as the paper observes for the base path.",
        "",
    ]
    return lines


def render_markdown(results: dict[str, Any], out_dir: Path) -> str:
    """The report text; PNGs in `out_dir` are linked by their file names."""
    p = results["plant"]
    lines = [
        "# SoPrA with the soft prismatic base: the paper's experiments in SIMULATION",
        "",
        "Every figure below comes from the simulated plant, not hardware. The plant differs "
        "from the controller's model on purpose:",
        "",
        *[f"- {line}" for line in plant_lines(p)],
        f"- mocap drop rate {p['mocap_drop_rate']:g}; plant step {p['dt_s'] * 1e3:g} ms",
        f"- tracking, payload and tasks run on both plants: the pcc plant above, and the "
        f"same mismatch and noise on the rod plant ({ROD_PLANT.rod_links} links per segment)",
        "",
    ]
    if results.get("quick"):
        lines += ["**Quick run**: reduced sizes (smoke test), not the full experiment.", ""]
    lines += _section_workspace(results.get("workspace", {"missing": "not run"}))
    lines += _section_tracking(results)
    lines += _section_payload(results)
    lines += _section_tasks(results)
    lines += _section_lateral(results.get("lateral", {"error": "not run"}))
    pngs = sorted(out_dir.glob("*.png"))
    if pngs:
        lines += ["## Figures", ""]
        lines += [f"![{png.stem}]({png.name})" for png in pngs]
        lines.append("")
    secs = results.get("seconds", {})
    lines.append(
        "Run times: " + ", ".join(f"{k} {v:.0f} s" for k, v in secs.items()) + "." if secs else ""
    )
    if results.get("errors"):
        lines += ["", "## Errors", ""]
        for name, tb in results["errors"].items():
            lines += [f"{name}:", "```", tb.strip(), "```"]
    return "\n".join(lines) + "\n"
