"""``lvio compare``: the paper-style accuracy table of several systems on one or more scenes.

For each scene (a ground truth and one estimate per system) every estimate is evaluated with
:func:`lvio.tools.metrics.evaluate`; the table holds the APE translation RMSE and STD (m) per
system (rows) and scene (columns), written as Markdown, CSV and JSON next to the plots (top view
over ground truth, APE over distance and time, box plot) and the effective ``config.yaml``.
A system without a result on a scene (``-`` as its file, or an evaluation error) shows ``n/a``
with the reason in the JSON and under the Markdown table.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from lvio.tools.eval_cmd import (
    EvalSettings,
    add_eval_options,
    load_trajectory,
    run_evaluation,
    settings_from_args,
)
from lvio.tools.metrics import EvalResult

from lvio.errors import DataError, LvioError
from lvio.runfolder import start_run


@dataclass
class CompareConfig:
    """What ``lvio compare`` ran: systems (with their alignment/format), scenes (GT + estimates), settings."""

    names: list[str] = field(default_factory=list)
    align: list[str] = field(default_factory=list)
    formats: list[str] = field(default_factory=list)
    scenes: dict[str, list[str]] = field(default_factory=dict)
    settings: EvalSettings = field(default_factory=EvalSettings)


@dataclass
class Cell:
    """One system on one scene: the result, or why there is none."""

    system: str
    scene: str
    result: EvalResult | None = None
    error: str = ""
    frame: str = ""

    def to_dict(self) -> dict:
        d: dict = {"system": self.system, "scene": self.scene}
        if self.result is None:
            d["error"] = self.error
        else:
            d.update(self.result.to_dict())
            d["frame"] = self.frame
        return d


def _per_system(values: list[str], n: int, what: str) -> list[str]:
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise DataError(f"{len(values)} values for {what} but {n} systems", "lvio compare",
                        f"give one {what} for all systems or one per system")
    return values


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_") or "scene"


def parse_scenes(args: argparse.Namespace) -> dict[str, tuple[Path, list[str]]]:
    """``{scene: (gt, [est per system])}`` from the positional GT EST... or repeated --scene NAME GT EST..."""
    scenes: dict[str, tuple[Path, list[str]]] = {}
    if args.scene and args.paths:
        raise DataError("give either GT EST... or --scene NAME GT EST..., not both", "lvio compare")
    if args.paths:
        if len(args.paths) < 2:
            raise DataError("need a ground truth and at least one estimate", "lvio compare", "lvio compare GT EST [EST ...]")
        gt = Path(args.paths[0])
        scenes[args.scene_name or gt.stem] = (gt, list(args.paths[1:]))
    for spec in args.scene or []:
        if len(spec) < 3:
            raise DataError(f"--scene {' '.join(spec)}: expected NAME GT EST [EST ...]", "lvio compare")
        if spec[0] in scenes:
            raise DataError(f"scene {spec[0]!r} given twice", "lvio compare")
        scenes[spec[0]] = (Path(spec[1]), list(spec[2:]))
    if not scenes:
        raise DataError("nothing to compare", "lvio compare", "lvio compare GT EST [EST ...] --names A B --out DIR")
    n = {len(e) for _, e in scenes.values()}
    if len(n) != 1:
        raise DataError(f"scenes list different numbers of estimates ({sorted(n)})", "lvio compare",
                        "give one estimate per system in every scene ('-' when a system has no result)")
    return scenes


def compare(args: argparse.Namespace) -> tuple[CompareConfig, dict[str, list[Cell]], dict]:
    """Evaluate every system on every scene; returns the config, cells per scene and ground truths."""
    scenes = parse_scenes(args)
    n_sys = len(next(iter(scenes.values()))[1])
    names = args.names or [Path(e).stem for e in next(iter(scenes.values()))[1]]
    if len(names) != n_sys:
        raise DataError(f"{len(names)} names for {n_sys} estimates", "lvio compare", "give one --names entry per estimate")
    if len(set(names)) != len(names):
        raise DataError(f"system names repeat: {names}", "lvio compare", "give distinct --names")
    aligns = _per_system(args.align, n_sys, "--align")
    formats = _per_system(args.est_format, n_sys, "--format")
    base = settings_from_args(args, aligns[0])
    cfg = CompareConfig(names, aligns, formats, {k: [str(g), *e] for k, (g, e) in scenes.items()}, base)
    cells: dict[str, list[Cell]] = {}
    gts: dict = {}
    for scene, (gt_path, ests) in scenes.items():
        gt, _ = load_trajectory(gt_path, args.gt_format, args, gt=True)
        gts[scene] = gt
        row = []
        for name, est_path, al, fmt in zip(names, ests, aligns, formats, strict=True):
            cell = Cell(name, scene)
            if est_path == "-":
                cell.error = "no result"
            else:
                try:
                    est, cell.frame = load_trajectory(Path(est_path), fmt, args)
                    s = EvalSettings(**{**base.__dict__, "align": al})
                    cell.result = run_evaluation(gt, est, s)
                    cell.result.frame = cell.frame
                except LvioError as exc:
                    cell.error = exc.line()
            row.append(cell)
        cells[scene] = row
    return cfg, cells, gts


def table_rows(cfg: CompareConfig, cells: dict[str, list[Cell]], digits: int = 3) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the paper table: system, then RMSE [m] and STD [m] per scene."""
    header = ["system"]
    for scene in cells:
        header += [f"{scene} RMSE [m]", f"{scene} STD [m]"]
    rows = []
    for k, name in enumerate(cfg.names):
        row = [name]
        for scene in cells:
            r = cells[scene][k].result
            row += ["n/a", "n/a"] if r is None else [f"{r.ape['rmse']:.{digits}f}", f"{r.ape['std']:.{digits}f}"]
        rows.append(row)
    return header, rows


def to_markdown(cfg: CompareConfig, cells: dict[str, list[Cell]]) -> str:
    header, rows = table_rows(cfg, cells)
    s = cfg.settings
    lines = ["# Trajectory accuracy (APE, translation)", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += ["", f"Alignment per system: {', '.join(f'{n}: {a}' for n, a in zip(cfg.names, cfg.align, strict=True))}; "
              f"association {s.assoc}; STD is the population standard deviation of the APE.", ""]
    lines += ["## Details", "", "| scene | system | n | mean [m] | median [m] | max [m] | RPE RMSE [m] | RPE RMSE [deg] | scale | frame |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for scene, row in cells.items():
        for c in row:
            r = c.result
            if r is None:
                lines.append(f"| {scene} | {c.system} | n/a | | | | | | | |")
                notes.append(f"- {c.system} on {scene}: {c.error}")
            else:
                lines.append(f"| {scene} | {c.system} | {r.ape['n']} | {r.ape['mean']:.3f} | {r.ape['median']:.3f} | "
                             f"{r.ape['max']:.3f} | {r.rpe['rmse']:.4f} | {r.rpe_rot['rmse']:.3f} | "
                             f"{r.alignment.scale:.4f} | {c.frame.split(' ')[0]} |")
    lines.append(f"\nRPE: delta {s.rpe_delta:g} {s.rpe_unit}, {'all' if s.rpe_all_pairs else 'consecutive'} pairs.")
    if notes:
        lines += ["", "No result:", *notes]
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, cfg: CompareConfig, cells: dict[str, list[Cell]], gts: dict, plots: bool = True) -> list[Path]:
    header, rows = table_rows(cfg, cells, digits=6)
    written = [out / "table.md", out / "table.csv", out / "results.json"]
    written[0].write_text(to_markdown(cfg, cells))
    with written[1].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    doc = {"table": {"header": header, "rows": rows},
           "scenes": {scene: [c.to_dict() for c in row] for scene, row in cells.items()}}
    written[2].write_text(json.dumps(doc, indent=2))
    if plots:
        from lvio.tools.plots import plot_ape_box, plot_ape_over, plot_top_view

        for scene, row in cells.items():
            ok = [c for c in row if c.result is not None]
            if not ok:
                continue
            sl = _slug(scene)
            res = [c.result for c in ok]
            nm = [c.system for c in ok]
            written += [plot_top_view(gts[scene], [r.est_aligned for r in res], nm, out / f"top_view_{sl}.png",
                                      title=f"{scene}: top view"),
                        plot_ape_over(res, nm, out / f"ape_distance_{sl}.png", "distance", f"{scene}: APE over distance"),
                        plot_ape_over(res, nm, out / f"ape_time_{sl}.png", "time", f"{scene}: APE over time"),
                        plot_ape_box(res, nm, out / f"ape_box_{sl}.png", f"{scene}: APE distribution")]
    return written


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Compare systems against ground truth, paper style: APE RMSE and STD (m) per system and scene,\n"
        "as table.md, table.csv and results.json, plus PNG plots (top view over ground truth, APE over\n"
        "distance and time, box plot) and config.yaml, in --out DIR. '-' as an estimate: no result.\n\n"
        "examples:\n"
        "  lvio compare gt.csv lvio.tum orbslam2.txt --names lvio ORB-SLAM2 --align se3 sim3 --out runs/cmp\n"
        "  lvio compare --scene corridor gt1.txt a1.txt b1.txt --scene roadway gt2.txt a2.txt - \\\n"
        "               --names lvio LIO-Mapping --out runs/table\n"
        "  lvio compare gt.txt KeyFrameTrajectory.txt rgbdslam.txt --format orbslam tum --align sim3 se3 --out runs/tum"
    )
    p.add_argument("paths", nargs="*", metavar="GT EST", help="ground truth, then one estimate per system")
    p.add_argument("--scene", action="append", nargs="+", metavar="NAME GT EST",
                   help="a scene: name, ground truth, one estimate per system (repeat for several scenes)")
    p.add_argument("--scene-name", help="column name of the scene given positionally (default: the GT file name)")
    p.add_argument("--names", nargs="+", help="system names, in estimate order (default: file names)")
    p.add_argument("--out", type=Path, help="output folder (default runs/compare-<time>)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    add_eval_options(p, per_system=True)


def run(args: argparse.Namespace) -> int:
    cfg, cells, gts = compare(args)
    out = start_run(args.out, cfg, prefix="compare")
    write_outputs(out, cfg, cells, gts, plots=not args.no_plots)
    print(to_markdown(cfg, cells))
    print(f"wrote table.md, table.csv, results.json{'' if args.no_plots else ' and plots'} to {out}")
    if all(c.result is None for row in cells.values() for c in row):
        raise DataError("no system could be evaluated on any scene", "lvio compare", "see the reasons above")
    return 0
