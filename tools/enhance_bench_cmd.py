"""``lvio enhance-bench``: every enhancement method on paired data and on sequences.

Writes DIR/report.md (feature table like the seed paper's, quality table like the seeds'),
DIR/results.json and DIR/montage.png (the same frames through every method, incl. a dark and a
back-lit one), plus the effective config.yaml.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from lvio.tools.enhance_cmd import BAG_EXT, IMAGE_EXT, _read

from lvio.errors import DataError


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Benchmark the enhancement methods: PSNR / SSIM / Delta-E and verified feature matches on\n"
        "low/normal pairs (folders low/ and high/ with the same file names), and consecutive-frame\n"
        "match success on sequences (a folder of images, an EuRoC folder or a bag). --derive adds\n"
        "darkened / back-lit copies of each sequence (reported as derived data).\n\n"
        "examples:\n"
        "  lvio enhance-bench --pairs ../shared/data/lol_train20 --out runs/enhance\n"
        "  lvio enhance-bench --pairs ../shared/data/lol_train20 \\\n"
        "      --sequence ../shared/data/euroc_v101_micro --derive dark --derive backlit --out runs/enhance\n"
        "  lvio enhance-bench --sequence sim:roadway:dark --sequence sim:roadway:backlit --out runs/enhance_sim\n"
        "  lvio enhance-bench --sequence run.bag --methods raw,clahe,default --out runs/enhance_bag"
    )
    p.add_argument("--pairs", type=Path, action="append", default=[], help="folder with low/ and high/ (repeatable)")
    p.add_argument("--sequence", type=Path, action="append", default=[],
                   help="image folder, EuRoC folder, bag, or sim:PRESET:dark|backlit (the simulator)")
    p.add_argument("--derive", action="append", default=[], choices=["dark", "backlit"],
                   help="also run derived copies of each real sequence (darkened; darkened + lamp)")
    p.add_argument("--max-frames", type=int, default=60, help="frames per sequence (default 60)")
    p.add_argument("--sim-camera", default="640x360@30", help="simulator camera WxH@HZ for sim: sequences (30 Hz: ZED 2i)")
    p.add_argument("--methods", default=None, help="comma-separated subset (default: all)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="YAML with EnhanceConfig keys")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")


def load_pairs(folder: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    low, high = folder / "low", folder / "high"
    if not low.is_dir() or not high.is_dir():
        raise DataError("pairs folder needs low/ and high/ subfolders", str(folder), "e.g. LOL's layout")
    names = sorted(f.name for f in low.iterdir() if f.suffix.lower() in IMAGE_EXT and (high / f.name).exists())
    if not names:
        raise DataError("no image pairs (same name in low/ and high/)", str(folder))
    return [(n, _read(low / n), _read(high / n)) for n in names]


SIM_WHERE = {"dark": ("dark", 0.3), "backlit": ("arch_sets", 0.5)}  # sequence -> (segment kind, fraction)


def load_sim(spec: str, max_frames: int, camera: str = "640x360@30") -> tuple[list[np.ndarray], dict]:
    """``sim:PRESET:dark|backlit``: consecutive simulator frames in the dark stretch (headlights and
    lamps off) or among the roadway lamps (back-lit), rendered at ``camera`` (WxH@HZ)."""
    from lvio.datasets.sim import make_sim
    from lvio.datasets.sim.writer import segment_time

    parts = spec.split(":")
    if len(parts) != 3 or parts[2] not in SIM_WHERE:
        raise DataError(f"bad simulator sequence {spec!r}", "--sequence", "use sim:PRESET:dark or sim:PRESET:backlit")
    size, hz = camera.split("@")
    w, h = (int(v) for v in size.lower().split("x"))
    ds = make_sim(parts[1], seed=0, camera=(w, h, float(hz)))
    kind, frac = SIM_WHERE[parts[2]]
    k0 = int(round(segment_time(ds, kind, frac) * float(hz)))
    frames = [ds.image(k).array for k in range(k0, k0 + max_frames)]
    infos = [ds.camera.info[k] for k in range(k0, k0 + max_frames)]
    meta = {"t0": k0 / float(hz), "camera": camera, "mean_level": float(np.mean([i.mean_level for i in infos])),
            "saturated": float(np.mean([i.saturated for i in infos])),
            "frames_with_lamps": int(sum(i.lamps_visible > 0 for i in infos))}
    return frames, meta


def load_sequence(src: Path, max_frames: int) -> list[np.ndarray]:
    if src.is_dir() and (src / "mav0" / "cam0" / "data").is_dir():
        src = src / "mav0" / "cam0" / "data"
    if src.is_dir() and not any(src.glob("*.db3")) and not any(src.glob("*.mcap")):
        files = sorted(f for f in src.iterdir() if f.suffix.lower() in IMAGE_EXT)[:max_frames]
        if len(files) < 2:
            raise DataError("a sequence needs at least 2 images", str(src))
        return [_read(f) for f in files]
    if src.suffix.lower() in BAG_EXT or src.is_dir():
        from lvio.datasets.open import open_dataset

        ds = open_dataset(src)
        frames = []
        for m in ds.read(kinds=["camera"]):
            frames.append(m.array)
            if len(frames) >= max_frames:
                break
        if len(frames) < 2:
            raise DataError("fewer than 2 camera images", str(src))
        return frames
    raise DataError("not a sequence", str(src), "give an image folder, an EuRoC folder or a bag")


def derive(frames: list[np.ndarray], kind: str) -> list[np.ndarray]:
    from lvio.enhance.synth import add_lamp, darken

    out = []
    for k, f in enumerate(frames):
        d = darken(f, seed=k)
        out.append(add_lamp(d) if kind == "backlit" else d)
    return out


def _tile(img: np.ndarray, w: int, label: str) -> np.ndarray:
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h = int(round(img.shape[0] * w / img.shape[1]))
    t = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    cv2.rectangle(t, (0, 0), (w, 16), (0, 0, 0), -1)
    cv2.putText(t, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return t


def montage(rows: list[tuple[str, np.ndarray, np.ndarray | None]], methods: list[str], cfg, w: int = 200) -> np.ndarray:
    """Rows of (label, input, reference or None): the input through every method, then the reference."""
    from lvio.enhance.pipeline import Enhancer

    lines = []
    for label, img, ref in rows:
        tiles = [_tile(Enhancer(cfg, m)(img), w, f"{label}: {m}") for m in methods]
        if ref is not None:
            tiles.append(_tile(ref, w, f"{label}: reference"))
        h = max(t.shape[0] for t in tiles)
        tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, 0, cv2.BORDER_CONSTANT) for t in tiles]
        lines.append(np.hstack(tiles))
    width = max(x.shape[1] for x in lines)
    lines = [cv2.copyMakeBorder(x, 0, 2, 0, width - x.shape[1], cv2.BORDER_CONSTANT) for x in lines]
    return np.vstack(lines)


def fingerprint(arrays) -> str:
    """md5 of the input images (shapes and bytes): two runs whose numbers differ can be told apart
    into 'the input changed' (e.g. the simulator was edited) and 'the pipeline is not deterministic'."""
    h = hashlib.md5()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _row(r) -> dict:
    d = {k: v for k, v in asdict(r).items() if k != "per_item"}
    d["success"] = r.success
    d["per_item"] = r.per_item
    return d


def report(results: dict) -> str:
    lines = ["# lvio enhance-bench", "",
             "Feature detector/descriptor: Shi-Tomasi corners on the Rec. 601 gray above a noise-adaptive floor "
             "(2.5x the 99.9th percentile response of the local sensor noise, corrected for its spatial "
             "correlation; lvio.enhance.features.corners, the front end's detector) + upright ORB, Hamming ratio "
             "+ mutual check; pairs verified by the same-pose 3 px rule, sequences by pyramidal LK tracking "
             "(41x41 window, 3 levels, forward-backward 1 px) and a RANSAC fundamental matrix (1 px). "
             "Match success = verified / extracted (points in the first image).",
             "Quality protocol: sRGB 8-bit, full image, no GT-mean correction; PSNR over all channels, "
             "SSIM (Gaussian 11x11, sigma 1.5) averaged over channels, CIEDE2000 mean. NIQE/BRISQUE: not "
             "available offline (no maintained package ships their models for this stack).", ""]
    for name, block in results["pairs"].items():
        lines += [f"## Pairs: {name} ({block['n_pairs']} pairs; input md5 {block['md5'][:12]})", "",
                  "| method | PSNR dB | SSIM | Delta-E | points | matches | verified | success % | ms/frame |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for m, r in block["methods"].items():
            lines.append(f"| {m} | {r['psnr_db']:.2f} | {r['ssim']:.3f} | {r['delta_e']:.2f} | {r['extracted']} | "
                         f"{r['matched']} | {r['verified']} | {100 * r['success']:.1f} | {r['ms_per_frame']:.1f} |")
        lines.append("")
    for name, block in results["sequences"].items():
        lines += [f"## Sequence: {name} ({block['n_frames']} frames{', DERIVED data' if block['derived'] else ''}; "
                  f"input mean {block['mean_in']:.1f}/255, {100 * block['saturated_in']:.2f} % saturated; "
                  f"input md5 {block['md5'][:12]})", "",
                  "| method | points | points/frame | matches | verified | success % | ms/frame |",
                  "|---|---|---|---|---|---|---|"]
        for m, r in block["methods"].items():
            lines.append(f"| {m} | {r['extracted']} | {r['extracted'] / max(r['n'], 1):.0f} | {r['matched']} | "
                         f"{r['verified']} | {100 * r['success']:.1f} | {r['ms_per_frame']:.1f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from lvio.enhance.evaluate import evaluate_pairs, evaluate_sequence
    from lvio.enhance.pipeline import METHODS, EnhanceConfig
    from lvio.enhance.synth import add_lamp

    from lvio.config import load_config
    from lvio.runfolder import start_run

    if not args.pairs and not args.sequence:
        raise DataError("nothing to benchmark", "lvio enhance-bench", "give --pairs DIR and/or --sequence PATH")
    cfg = load_config(EnhanceConfig, args.config, args.sets)
    methods = args.methods.split(",") if args.methods else list(METHODS)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise DataError(f"unknown method(s) {bad}", "--methods", f"choose from {list(METHODS)}")
    out = start_run(args.out, cfg, "enhance")
    results: dict = {"methods": methods, "pairs": {}, "sequences": {}}
    rows: list[tuple[str, np.ndarray, np.ndarray | None]] = []
    for folder in args.pairs:
        pairs = load_pairs(folder)
        res = evaluate_pairs(pairs, methods, cfg)
        results["pairs"][folder.name] = {"path": str(folder), "n_pairs": len(pairs),
                                         "md5": fingerprint(a for p in pairs for a in p[1:]),
                                         "methods": {m: _row(r) for m, r in res.items()}}
        darkest = min(pairs, key=lambda p: float(p[1].mean()))
        rows.append((f"{folder.name}/{darkest[0]} dark", darkest[1], darkest[2]))
        rows.append((f"{folder.name}/{darkest[0]} back-lit (derived)", add_lamp(darkest[1]), darkest[2]))
        print(f"pairs {folder}: {len(pairs)} pairs evaluated")
    for src in args.sequence:
        meta: dict = {}
        if str(src).startswith("sim:"):
            frames, meta = load_sim(str(src), args.max_frames, args.sim_camera)
            label = str(src)
        else:
            frames, label = load_sequence(src, args.max_frames), src.name
        derived_kinds = [] if meta else args.derive  # simulator frames are dark / back-lit already
        variants = [(label, frames, False)] + [(f"{label} ({k}, derived)", derive(frames, k), True)
                                               for k in derived_kinds]
        for name, fr, derived in variants:
            res = evaluate_sequence(fr, methods, cfg)
            results["sequences"][name] = {"path": str(src), "n_frames": len(fr), "derived": derived,
                                          "md5": fingerprint(fr),
                                          "mean_in": float(np.mean([f.mean() for f in fr])),
                                          "saturated_in": float(np.mean([(f >= 250).mean() for f in fr])),
                                          "sim": meta, "methods": {m: _row(r) for m, r in res.items()}}
            rows.append((name, fr[len(fr) // 2], None))
            print(f"sequence {name}: {len(fr)} frames evaluated")
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    (out / "report.md").write_text(report(results))
    cv2.imwrite(str(out / "montage.png"), montage(rows, methods, cfg))
    print(report(results))
    print(f"wrote {out / 'report.md'}, results.json, montage.png")
    return 0
