"""REPORT.md and the PNG plots of one benchmark run."""
from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

import cv2
import numpy as np

from .metrics import MIN_VISIBLE, TOLERANCE_M, TOLERANCE_REL

PLOTS = {"rotation": ["fig13_rotation.png"], "scale": ["fig5_matching.png"],
         "zoom": ["fig14_zoom.png", "table1_detectors.png"],
         "movie": ["table2_correspondences.png", "fig6_passes.png", "fig9_workers.png"]}


def machine() -> dict:
    """What produced the numbers: CPU model, cores, load, library versions."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "usable_cores": len(os.sched_getaffinity(0)),
            "load": [round(v, 2) for v in os.getloadavg()], "python": platform.python_version(),
            "opencv": cv2.__version__, "numpy": np.__version__, "opencv_threads": cv2.getNumThreads(),
            "date": datetime.datetime.now().isoformat(timespec="seconds")}


def _f(v, digits=1) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _table(header: list[str], rows: list[list]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *["| " + " | ".join(_f(c, 3 if isinstance(c, float) and abs(c) < 1.0 else 1) for c in r) + " |"
              for r in rows], ""]


def checks(results: dict) -> list[tuple[str, str, str, bool | None]]:
    """The issue's targets: (claim, measured, target, met) for whatever ran."""
    out = []
    if "scale" in results:
        rows = results["scale"]["rows"]
        sizes = sorted({r["db_models"] for r in rows})
        growth = sizes[-1] / sizes[0]
        for mode, bound in (("moped k=4", 2.0), ("moped k=30", 2.0), ("posesec", None)):
            t = {r["db_models"]: r["match_ms"] for r in rows if r["mode"] == mode}
            if sizes[0] not in t or sizes[-1] not in t:  # not run (moped bench scale --modes)
                continue
            ratio = t[sizes[-1]] / t[sizes[0]]
            target = f"<= {bound:.0f}x for 10x" if bound else "about linear (~10x for 10x)"
            met = None if growth < 10 else (ratio <= bound if bound else ratio >= 0.5 * growth)
            out.append((f"{mode} matching time, {sizes[0]} -> {sizes[-1]} models ({growth:.0f}x)",
                        f"{t[sizes[0]]:.0f} -> {t[sizes[-1]]:.0f} ms ({ratio:.2f}x)", target, met))
    if "rotation" in results:
        for r in results["rotation"]["rows"]:
            if r["resolution"] == "1000x750":
                out.append(("Rotation 1000x750 recall", f"{r['recall']:.3f} ({r['found']}/{r['instances']})",
                            ">= 0.9", r["recall"] >= 0.9))
                out.append(("Rotation 1000x750 precision", f"{r['precision']:.3f} ({r['correct']}/{r['detections']})",
                            ">= 0.98", r["precision"] >= 0.98))
    if "zoom" in results:
        sift = [r for r in results["zoom"]["rows"] if r["detector"] == "sift"]
        worst = min(sift, key=lambda r: r["recall"])
        out.append(("Zoom recall at every distance (worst)", f"{worst['recall']:.3f} at {worst['distance_mm']} mm",
                    ">= 0.9", worst["recall"] >= 0.9))
    return out


def write_report(results: dict, info: dict, out: Path, quick: bool, wall_s: float) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# MOPED paper benchmarks{' (quick)' if quick else ''}", "",
             f"Machine: {info['cpu']}, {info['cores']} cores ({info['usable_cores']} usable), shared with other "
             f"work (load average at start {info['load']}); Python {info['python']}, OpenCV {info['opencv']} "
             f"({info['opencv_threads']} threads), numpy {info['numpy']}; {info['date']}; "
             f"all numbers from this one run of {wall_s / 60:.1f} min (`moped bench {' '.join(results)}"
             f"{' --quick' if quick else ''}`).", "",
             f"Scoring: a detection is correct when its model is the instance's and its translation is within "
             f"max({TOLERANCE_M * 100:.0f} cm, {TOLERANCE_REL * 100:.0f}% of the distance); pairs are one to one, "
             f"closest first. Recall counts instances at least {MIN_VISIBLE:.0%} visible (instance-id masks "
             f"rendered in the painter's order); errors are medians over found instances.", ""]
    found = checks(results)
    if found:
        lines += ["## Targets", ""]
        if quick:
            lines += ["Quick run: the samples are small; the targets are meant for the full run.", ""]
        lines += _table(["claim", "measured", "target", "met"],
                        [[c, m, t, "yes" if ok else ("n/a (needs the full run)" if ok is None else "**no**")]
                         for c, m, t, ok in found])
    for name, section in results.items():
        lines += globals()[f"_section_{name}"](section)
        _plot(name, section, out)
        lines += [f"![{p}]({p})" for p in PLOTS[name]] + [""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path


def _section_rotation(s: dict) -> list[str]:
    rows = s["rows"]
    return ["## Rotation benchmark (Fig. 13 left)", "",
            f"{rows[0]['images']} piles per resolution of {min(s['instances'])} to {max(s['instances'])} card "
            f"instances ({', '.join(map(str, s['instances']))}), {min(s['models'])} to {max(s['models'])} models "
            f"each, plus 10 distractor cards, occluders, light field, blur, noise and JPEG; database "
            f"{rows[0]['db_models']} models, {rows[0]['db_features']} features; overrides {s['overrides']}.", "",
            *_table(["resolution", "features", "extract ms", "match ms", "latency ms", "FPS", "recall", "precision",
                     "t err mm", "r err deg"],
                    [[r["resolution"], int(r["features"]), r["extract_ms"], r["match_ms"], r["latency_ms"], r["fps"],
                      r["recall"], r["precision"], r["t_err_mm"], r["r_err_deg"]] for r in rows])]


def _section_scale(s: dict) -> list[str]:
    rows = s["rows"]
    return ["## Matching modes against database size (Fig. 5, Fig. 13 right)", "",
            f"The same {rows[0]['images']} Rotation image(s) at {rows[0]['resolution']} (100 instances of the "
            f"first {s.get('scene_models', 20)} models), matched against growing databases. Matching time and latency "
            f"are medians.",
            "", *_table(["models", "features", "mode", "index build ms", "match ms", "latency ms", "matches",
                         "recall", "precision"],
                        [[r["db_models"], r["db_features"], r["mode"], r["build_ms"], r["match_ms"], r["latency_ms"],
                          int(r["matches"]), r["recall"], r["precision"]] for r in rows])]


def _section_zoom(s: dict) -> list[str]:
    rows = s["rows"]
    sift = [r for r in rows if r["detector"] == "sift"]
    lines = ["## Zoom benchmark (Fig. 14, Table I)", "",
             f"A 16 x 10 board of 160 cards ({sift[0]['db_models']} models, each {160 // sift[0]['db_models']} times, "
             f"72 mm wide) seen by a 60-degree camera at "
             f"{sift[0]['resolution']}, tilted 8 degrees; default configuration.", "",
             *_table(["distance mm", "cards in view", "counted", "features", "extract ms", "match ms", "latency ms",
                      "recall", "precision", "t err mm"],
                     [[r["distance_mm"], r["in_view"], r["instances"], r["features"], r["extract_ms"], r["match_ms"],
                       r["latency_ms"], r["recall"], r["precision"], r["t_err_mm"]] for r in sift]),
             "Table I with the detectors of the pip OpenCV build (SURF is not in it): ORB and AKAZE use databases "
             "built from the same card faces with their own binary descriptors, FLANN LSH 2-NN matching with "
             "Lowe's ratio 0.8, then the same steps 3-7. Means over the distances:", ""]
    table = []
    for kind in ("sift", "orb", "akaze"):
        k = [r for r in rows if r["detector"] == kind]
        if k:
            table.append([kind, *(float(np.mean([r[key] for r in k])) for key in
                                  ("extract_ms", "latency_ms", "correct", "recall")), k[0]["db_features"]])
    return lines + _table(["detector", "extract ms", "latency ms", "objects recognised", "recall", "db features"],
                          table)


def _section_movie(s: dict) -> list[str]:
    lines = ["## Movie benchmarks (Table II, Table III, Fig. 6, Fig. 9)", ""]
    for r in s["synthetic"]:
        lines += [f"Synthetic movie: a camera moving smoothly over a table of cards, {r['frames']} frames at "
                  f"{r['resolution']}, up to {r['max_instances']} instances at least half visible per frame, database "
                  f"{r['db_models']} models ({r['db_features']} features), default configuration.", "",
                  *_table(["frames", "latency ms", "latency sd ms", "FPS", "match ms", "recall", "precision",
                           "t err mm", "r err deg"],
                          [[r["frames"], r["latency_ms"], r["latency_sd_ms"], r["fps"], r["match_ms"], r["recall"],
                            r["precision"], r["t_err_mm"], r["r_err_deg"]]])]
    if s["real"]:
        lines += ["Real frames (`../shared/moped-example`, 6 frames, 14 models): recall against the clearly visible "
                  "instances of `tests/real_data.py`, precision against its at-most counts.", "",
                  *_table(["mode", "latency ms", "FPS", "match ms", "matches", "clustered", "final", "recall",
                           "precision"],
                          [[r["mode"], r["latency_ms"], r["fps"], r["match_ms"], r["counts"]["matches"],
                            r["counts"]["clustered"], r["counts"]["final_matches"], r["recall"], r["precision"]]
                           for r in s["real"]])]
    n = s["modes"][0]["frames"]
    lines += [f"Table II on {n} frames of the synthetic movie: correspondences after matching, after clustering and "
              "final (fine-pass inliers of the reported objects), per matching mode.", "",
              *_table(["mode", "after matching", "after clustering", "final", "match ms", "objects found", "recall",
                       "precision"],
                      [[r["variant"], r["counts"]["matches"], r["counts"]["clustered"], r["counts"]["final_matches"],
                        r["match_ms"], r["correct"] / r["frames"], r["recall"], r["precision"]] for r in s["modes"]]),
              "Fig. 6, single pass (steps 1-3, one RANSAC + LM pass with the fine pass's iterations, error bound and "
              "inliers and the coarse pass's 4 objects per cluster, then pose filtering) against MOPED's double pass:",
              "", *_table(["variant", "latency ms", "pose estimation ms", "recall", "precision", "t err mm",
                           "r err deg"],
                          [[r["variant"], r["latency_ms"], r["pose_ms"], r["recall"], r["precision"], r["t_err_mm"],
                            r["r_err_deg"]] for r in s["passes"]]),
              "Fig. 9, pose-estimation threads of the in-process pipeline (clusters largest first over a thread "
              "pool; this machine has 2 cores, so 4 threads cannot beat 2):", "",
              *_table(["threads", "pose estimation ms", "latency ms", "recall", "precision"],
                      [[r["threads"], r["pose_ms"], r["latency_ms"], r["recall"], r["precision"]]
                       for r in s["threads"]])]
    return lines


def _plot(name: str, s: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if name == "rotation":
        rows = s["rows"]
        fig, ax = plt.subplots(figsize=(6, 4))
        px = [int(r["resolution"].split("x")[0]) * int(r["resolution"].split("x")[1]) / 1e6 for r in rows]
        for key, label in (("extract_ms", "SIFT extraction"), ("match_ms", "matching"), ("latency_ms", "total")):
            ax.plot(px, [r[key] for r in rows], "o-", label=label)
        ax.set(xlabel="megapixels", ylabel="median ms", title="Rotation: latency against resolution")
        ax.legend()
        _save(fig, out / PLOTS[name][0])
    elif name == "scale":
        rows = s["rows"]
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
        for mode in dict.fromkeys(r["mode"] for r in rows):
            k = [r for r in rows if r["mode"] == mode]
            a.plot([r["db_models"] for r in k], [r["match_ms"] for r in k], "o-", label=mode)
            b.plot([r["db_models"] for r in k], [r["latency_ms"] for r in k], "o-", label=mode)
        a.set(xlabel="models in the database", ylabel="matching ms", yscale="log", title="Fig. 5: matching time")
        b.set(xlabel="models in the database", ylabel="latency ms", yscale="log", title="Fig. 13: latency")
        a.legend()
        _save(fig, out / PLOTS[name][0])
    elif name == "zoom":
        sift = [r for r in s["rows"] if r["detector"] == "sift"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for key, label in (("extract_ms", "SIFT extraction"), ("match_ms", "matching"), ("latency_ms", "total")):
            ax.plot([r["in_view"] for r in sift], [r[key] for r in sift], "o-", label=label)
        ax.set(xlabel="cards in view (1100 mm ... 300 mm)", ylabel="ms", title="Fig. 14: Zoom, MOPED")
        ax.legend()
        _save(fig, out / PLOTS[name][0])
        kinds = [k for k in ("sift", "orb", "akaze") if any(r["detector"] == k for r in s["rows"])]
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
        a.bar(kinds, [np.mean([r["latency_ms"] for r in s["rows"] if r["detector"] == k]) for k in kinds])
        a.set(ylabel="mean latency ms", title="Table I: time")
        b.bar(kinds, [np.mean([r["correct"] for r in s["rows"] if r["detector"] == k]) for k in kinds])
        b.set(ylabel="objects recognised per image", title="Table I: objects")
        _save(fig, out / PLOTS[name][1])
    elif name == "movie":
        modes = s["modes"]
        fig, ax = plt.subplots(figsize=(7, 4))
        x = np.arange(len(modes))
        for j, (key, label) in enumerate((("matches", "after matching"), ("clustered", "after clustering"),
                                          ("final_matches", "final"))):
            ax.bar(x + (j - 1) * 0.27, [r["counts"][key] for r in modes], 0.27, label=label)
        ax.set_xticks(x, [r["variant"] for r in modes])
        ax.set(ylabel="correspondences per frame", title="Table II: synthetic movie")
        ax.legend()
        _save(fig, out / PLOTS[name][0])
        fig, ax = plt.subplots(figsize=(5, 4))
        ax.bar([r["variant"] for r in s["passes"]], [r["latency_ms"] for r in s["passes"]], label="total")
        ax.bar([r["variant"] for r in s["passes"]], [r["pose_ms"] for r in s["passes"]], label="pose estimation")
        ax.set(ylabel="mean ms per frame", title="Fig. 6: single vs double pass")
        ax.legend()
        _save(fig, out / PLOTS[name][1])
        fig, ax = plt.subplots(figsize=(5, 4))
        t = s["threads"]
        ax.plot([r["threads"] for r in t], [r["pose_ms"] for r in t], "o-", label="pose estimation")
        ax.plot([r["threads"] for r in t], [r["latency_ms"] for r in t], "o-", label="total")
        ax.set(xlabel="threads", ylabel="mean ms per frame", xticks=[1, 2, 4], title="Fig. 9: workers")
        ax.legend()
        _save(fig, out / PLOTS[name][2])


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt
    plt.close(fig)
