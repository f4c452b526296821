"""The figures of one `opengs run` results directory, and the tables scripts/bench prints.

Everything is read from what the run wrote, never assumed from the command line:
- `metrics.json` (src/experiment/metrics.rs): frames, keyframes, frames scored, wall time, mean push
  time, ATE, PSNR and, from builds that have them, `stage_seconds`, `stage_renders`, `mapping`,
  `rasterizer`. Keys a build lacks are missing, and the figure that needs them falls back or is None.
- the run's log: the tracking and mapping image sizes ("slam instance created"), the rasterizer
  actually used ("pipeline created"), and the mapper's own seconds per mapped keyframe
  ("map initialised" / "keyframe mapped"), the fallback for builds without `stage_seconds`.
- `renders/*.png`: the evaluation size, i.e. the size PSNR and SSIM were computed at (each PNG is
  observed | 4 px gap | rendered, src/bin/opengs/report.rs).
"""

import json
import os
import re
import struct
import statistics

# Stage keys of the shared metrics contract: tracking stages run once per pushed frame, mapping
# stages once per mapped keyframe.
TRACKING_STAGES = ("prepare", "front_end", "prior", "refine", "keyframe_decision")
MAPPING_STAGES = ("insertion", "bundle_adjustment", "densify_prune")
# Item-4 figures (tracking latency, refusals while the mapper is busy) where a build writes them.
EXTRA_KEY = re.compile(r"latency|percentile|_p50|_p90|_p95|_p99|refus|busy", re.I)

ANSI = re.compile(r"\x1b\[[0-9;]*m")
INTRINSICS = re.compile(r"(tracking|mapping)=Intrinsics \{[^}]*?width: (\d+), height: (\d+)")
MAPPER_INIT_S = re.compile(r"map initialised .*?seconds: ([0-9.eE+-]+)")
MAPPER_KF_S = re.compile(r"keyframe mapped .*?seconds=([0-9.eE+-]+)")
PIPELINE = re.compile(r'pipeline created backend="?([^" ]+)"? reason=(.*?) frontend=')

# The table's figures (key, heading); ratio() says which way each ratio goes.
FIGURES = [
    ("fps", "frames/s"),
    ("track_ms", "ms/tracked frame"),
    ("push_ms", "mean push ms"),
    ("kf_ms", "ms/keyframe"),
    ("renders_per_kf", "renders/keyframe"),
    ("ate_rmse", "ATE rmse"),
    ("psnr_db", "PSNR dB"),
]
TIME_FIGURES = {"track_ms", "kf_ms", "push_ms", "seconds"}
RATE_FIGURES = {"fps"}


def png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return struct.unpack(">II", head[16:24])


def eval_size(run_dir):
    """(w, h) the images were scored at, from the evaluation renders; None when none was kept."""
    renders = os.path.join(run_dir, "renders")
    if not os.path.isdir(renders):
        return None
    sizes = set()
    for name in sorted(os.listdir(renders)):
        if name.endswith(".png"):
            s = png_size(os.path.join(renders, name))
            if s:
                sizes.add(((s[0] - 4) // 2, s[1]))
    if len(sizes) != 1:
        return None if not sizes else sorted(sizes)
    return sizes.pop()


def parse_log(log_path):
    out = {"sizes": {}, "mapper_seconds": [], "backend": None, "backend_reason": None}
    if not os.path.exists(log_path):
        return out
    with open(log_path, errors="replace") as f:
        for line in f:
            line = ANSI.sub("", line)
            if "slam instance created" in line:
                for which, w, h in INTRINSICS.findall(line):
                    out["sizes"][which] = (int(w), int(h))
            m = MAPPER_INIT_S.search(line) or MAPPER_KF_S.search(line)
            if m:
                out["mapper_seconds"].append(float(m.group(1)))
            m = PIPELINE.search(line)
            if m:
                # The rasterizer's own name: "wgpu" is the GPU one.
                name = {"wgpu": "gpu"}.get(m.group(1), m.group(1))
                out["backend"], out["backend_reason"] = name, m.group(2).strip()
    return out


def _sum(d, keys):
    vals = [d.get(k) for k in keys]
    if any(v is None for v in vals):
        return None
    return float(sum(vals))


def extra_figures(obj, prefix=""):
    """Flattened metrics keys that look like tracking-latency or mapper-busy figures."""
    found = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            name = f"{prefix}{k}"
            if EXTRA_KEY.search(k):
                found[name] = v
            elif isinstance(v, dict):
                found.update(extra_figures(v, name + "."))
    return found


def run_figures(run_dir, log_path):
    """Settings and figures of one finished run (None values where the run did not say)."""
    mpath = os.path.join(run_dir, "metrics.json")
    if not os.path.exists(mpath):
        return None
    with open(mpath) as f:
        m = json.load(f)
    log = parse_log(log_path)
    frames = m.get("frames") or 0
    stages = m.get("stage_seconds")
    mapping = m.get("mapping") or {}
    kf_mapped = mapping.get("keyframes_mapped")

    fig = {
        "fps": m.get("frames_per_second"),
        "push_ms": m.get("mean_push_ms"),
        "seconds": m.get("seconds"),
        "ate_rmse": (m.get("ate_all") or {}).get("rmse"),
        "psnr_db": m.get("psnr_db"),
        "ssim": m.get("ssim"),
        "lpips": m.get("lpips"),
        "gaussians": m.get("gaussians"),
        "peak_rss_mib": (m["peak_rss_bytes"] / 2**20) if m.get("peak_rss_bytes") else None,
    }
    src = {}
    track_s = _sum(stages, TRACKING_STAGES) if stages else None
    map_s = _sum(stages, MAPPING_STAGES) if stages else None
    n_kf = kf_mapped if kf_mapped is not None else m.get("keyframes")
    if track_s is not None and frames:
        fig["track_ms"], src["track_ms"] = 1000 * track_s / frames, "stage_seconds"
    if map_s is not None and n_kf:
        fig["kf_ms"], src["kf_ms"] = 1000 * map_s / n_kf, "stage_seconds"
    if "track_ms" not in fig or "kf_ms" not in fig:
        # Builds without stage timing: the mapper logs its own seconds per mapped keyframe; in
        # inline mode a push includes the mapping it triggered, so the rest is tracking.
        ms = log["mapper_seconds"]
        if ms and "kf_ms" not in fig:
            fig["kf_ms"], src["kf_ms"] = 1000 * sum(ms) / len(ms), "log"
        if ms and "track_ms" not in fig and frames and fig["push_ms"] is not None:
            fig["track_ms"] = (fig["push_ms"] * frames - 1000 * sum(ms)) / frames
            src["track_ms"] = "push - mapping (log)"
    fig.setdefault("track_ms", None)
    fig.setdefault("kf_ms", None)

    renders = mapping.get("ba_view_renders")
    if renders is not None and n_kf:
        fig["renders_per_kf"], src["renders_per_kf"] = renders / n_kf, "mapping.ba_view_renders"
    elif m.get("stage_renders") and n_kf:
        sr = m["stage_renders"]
        fwd = [(sr.get(k) or {}).get("forward") for k in MAPPING_STAGES]
        if all(v is not None for v in fwd):
            fig["renders_per_kf"] = sum(fwd) / n_kf
            src["renders_per_kf"] = "stage_renders forward (mapping stages)"
    fig.setdefault("renders_per_kf", None)

    es = eval_size(run_dir)
    settings = {
        "frames": frames,
        "keyframes": m.get("keyframes"),
        "keyframes_mapped": kf_mapped if kf_mapped is not None else len(log["mapper_seconds"]),
        "frames_scored": m.get("frames_scored"),
        "tracking_size": log["sizes"].get("tracking"),
        "mapping_size": log["sizes"].get("mapping"),
        "eval_size": es,
        "backend": log["backend"],
        "backend_reason": log["backend_reason"],
        "mapping_iterations_per_keyframe": m.get("mapping_iterations_per_keyframe"),
    }
    extra = {k: v for k, v in extra_figures(m).items()}
    for k in ("stage_seconds", "stage_renders", "rasterizer", "mapping"):
        if k in m:
            extra[k] = m[k]
    return {"settings": settings, "figures": fig, "sources": src, "extra": extra}


def median_figures(runs):
    """Median of each figure over the repeats that produced it."""
    keys = sorted({k for r in runs for k in r["figures"]})
    out = {}
    for k in keys:
        vals = [r["figures"][k] for r in runs if r["figures"].get(k) is not None]
        out[k] = statistics.median(vals) if vals else None
    return out


def ate_by_seed(runs):
    """seed -> median ATE over that seed's repeats (None where no run of it gave one)."""
    by = {}
    for r in runs:
        v = (r.get("figures") or {}).get("ate_rmse")
        by.setdefault(r.get("seed", 0), [])
        if v is not None:
            by[r.get("seed", 0)].append(v)
    return {seed: (statistics.median(v) if v else None) for seed, v in sorted(by.items())}


def seed_line(side, by_seed):
    """`side: ATE by seed 0 / 1 / 2: a / b / c m; spread (max - min) / median x %`."""
    vals = [v for v in by_seed.values() if v is not None]
    seeds = " / ".join(str(s) for s in by_seed)
    ates = " / ".join(fmt(v, 4) for v in by_seed.values())
    spread = ""
    if len(vals) > 1 and statistics.median(vals) > 0:
        spread = f"; spread (max - min) / median {100 * (max(vals) - min(vals)) / statistics.median(vals):.0f} %"
    return f"- {side}: ATE by seed {seeds}: {ates} m{spread}"


def ratio(name, head, base):
    """head/base, except for times: base/head, so that > 1 always means 'head is faster'."""
    if head is None or base is None:
        return None
    if name in TIME_FIGURES:
        return base / head if head else None
    return head / base if base else None


def fmt(v, digits=3):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if abs(v) >= 100:
            return f"{v:.1f}"
        return f"{v:.{digits}f}"
    if isinstance(v, (list, tuple)):
        return "x".join(str(x) for x in v)
    return str(v)


def settings_line(s):
    return (f"frames {s['frames']}, tracking {fmt(s['tracking_size'])}, mapping "
            f"{fmt(s['mapping_size'])}, eval {fmt(s['eval_size'])}, scored {s['frames_scored']}, "
            f"keyframes {s['keyframes']} (mapped {s['keyframes_mapped']}), backend {s['backend']}")


def markdown(result):
    """bench.md: the figure table (median over repeats), ratios, then each workload's settings."""
    sides = [s for s in ("base", "head") if s in result["builds"]]
    lines = [f"# opengs pipeline benchmark ({result['started_utc']})", ""]
    for side in sides:
        b = result["builds"][side]
        lines.append(f"- {side}: {b['rev']} ({b['sha'][:10]}{', dirty' if b.get('dirty') else ''}), "
                     f"features `{b['features']}`, binary {b['bin']}")
    mach = result["machine"]
    lines.append(f"- machine: {mach['cpu']}, {mach['cores']} cores, {mach['mem_gib']} GiB, "
                 f"load {mach['load_start']} -> {mach.get('load_end')}"
                 + (f", GPU {mach['gpu']}" if mach.get("gpu") else ""))
    lines.append(f"- backend `{result['backend']}`, repeats {result['repeat']}, seeds "
                 f"{result.get('seeds', 1)} (median over both; builds alternate within each "
                 "repeat), inline mapping")
    lines.append("")
    head = ["workload", "build"] + [h for _, h in FIGURES] + ["exit"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for w in result["workloads"]:
        if w.get("skipped"):
            lines.append(f"| {w['name']} | skipped: {w['skipped']} |" + " |" * (len(head) - 2))
            continue
        for side in sides:
            med = w["median"].get(side)
            if med is None:
                rcs = ",".join(str(r["rc"]) for r in w["runs"][side])
                lines.append(f"| {w['name']} | {side} | no metrics (exit {rcs}; see the logs) |"
                             + " |" * (len(head) - 3))
                continue
            rcs = ",".join(str(r["rc"]) for r in w["runs"][side])
            lines.append("| " + " | ".join([w["name"], side] + [fmt(med.get(k)) for k, _ in FIGURES]
                                            + [rcs]) + " |")
        if "ratio" in w:
            lines.append("| " + " | ".join([w["name"], "**ratio**"]
                                            + [fmt(w["ratio"].get(k)) for k, _ in FIGURES] + [""]) + " |")
    lines += ["", "Ratios: head/base; for times base/head, so > 1 means head is faster (frames/s, "
              "ms) or higher (renders, ATE, PSNR). ms/tracked frame: the tracking stages of "
              "`stage_seconds` per frame, or, for builds without them, (sum of push times - the "
              "mapper's logged seconds) / frames; mean push ms includes the inline mapping. "
              "ms/keyframe: the mapping stages per mapped keyframe (or the mapper's logged seconds "
              "per mapping call; initialisation maps two keyframes in one). Each run's sources are "
              "listed below. Exit 1 with figures is opengs declining to vouch for image metrics "
              "on fewer than 10 scored frames; the figures are still the run's.", ""]
    lines.append("## Workloads")
    lines.append("")
    for w in result["workloads"]:
        lines.append(f"### {w['name']}")
        lines.append("")
        lines.append(f"`opengs {' '.join(w['args'])} --out DIR`")
        if w.get("frame_list"):
            lines.append(f"(frame list {w['frame_list']}: {w['frame_list_len']} frames)")
        for side, by_seed in (w.get("ate_by_seed") or {}).items():
            lines.append(seed_line(side, by_seed))
        for side in sides:
            for r in w.get("runs", {}).get(side, []):
                if r.get("settings"):
                    seed = f" seed {r['seed']}" if r.get("seed") else ""
                    lines.append(f"- {side} r{r['repeat']}{seed}: {settings_line(r['settings'])}; "
                                 f"sources {r.get('sources') or {}}")
                    extra = {k: v for k, v in (r.get("extra") or {}).items()
                             if k not in ("stage_seconds", "stage_renders", "rasterizer", "mapping")}
                    if extra:
                        lines.append(f"  - latency/refusal figures: {extra}")
        for note in w.get("notes", []):
            lines.append(f"- **{note}**")
        lines.append("")
    return "\n".join(lines) + "\n"
