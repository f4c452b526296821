"""scripts/bench's driver (see scripts/bench for usage): fixed pipeline workloads, one build or two
(the working tree and --baseline REV, built with the same features), alternating, figures from
each run's own outputs (scripts/bench_figures.py), written to OUT/bench.json and OUT/bench.md."""

import argparse
import datetime
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time

sys.dont_write_bytecode = True  # no __pycache__ in scripts/
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_figures as bf  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def workloads(kitti, lists_dir):
    """name -> (opengs arguments without --backend/--out, the data paths it needs, frame list or
    None). The full set is c4ac998's measured workloads; a change to one is a new
    name, never an edit of an existing one."""
    seq06 = os.path.join(kitti, "sequences", "06")
    q = ["--preset", "ci", "--resolution-scale", "0.25"]
    w = {
        "synthetic40_ci": (["run", "synthetic", "--preset", "ci", "--synthetic-frames", "40",
                            "--synthetic-size", "320x192"], (), None),
        "kitti06_ci_q": (["run", seq06, "--format", "kitti"] + q, (seq06,), None),
        "kitti06_default": (["run", seq06, "--format", "kitti"], (seq06,), None),
        # Live use: frames pushed at the camera's 10 Hz, mapping on its thread; compare its ATE
        # with kitti06_ci_q's and read `live` (push latency, keyframes refused for a busy
        # mapper). Builds before --rate-hz fail this workload.
        "kitti06_async10hz_ci_q": (["run", seq06, "--format", "kitti"] + q
                                   + ["--async", "--rate-hz", "10"], (seq06,), None),
    }
    for s in range(1, 6):
        fl = os.path.join(kitti, "frame_lists", f"06_stride1-3_seed{s}.txt")
        w[f"kitti06_stride_s{s}_ci_q"] = (["run", seq06, "--format", "kitti"] + q
                                          + ["--frames", fl], (seq06, fl), fl)
    quick = {
        "synthetic16_ci_small": (["run", "synthetic", "--preset", "ci", "--synthetic-frames", "16",
                                  "--synthetic-size", "160x96"], (), None),
    }
    first10 = os.path.join(lists_dir, "kitti06_first10.txt")
    quick["kitti06_10f_ci_q"] = (["run", seq06, "--format", "kitti"] + q + ["--frames", first10],
                                 (seq06,), first10)
    return w, quick


def sh(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw).stdout.strip()


def machine():
    cpu = "unknown"
    mem = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    gpu = None
    if shutil.which("nvidia-smi"):
        try:
            gpu = sh(["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"])
        except subprocess.CalledProcessError:
            pass
    return {"cpu": cpu, "cores": os.cpu_count(), "mem_gib": mem, "kernel": platform.release(),
            "load_start": " ".join(f"{x:.2f}" for x in os.getloadavg()), "gpu": gpu}


def crate_roots(exe):
    """The opengs-slam source trees whose code is in exe: each compilation unit's debug info (the
    release profile keeps it) names its compilation directory, a NUL-terminated absolute path.
    Dependencies compile under CARGO_HOME and the standard library under /rustc or /rust; of the
    other directory paths, those holding this package's Cargo.toml, or no longer there (a removed
    baseline worktree), are the trees."""
    with open(exe, "rb") as f:
        data = f.read()
    cargo_home = os.path.realpath(os.environ.get("CARGO_HOME", os.path.expanduser("~/.cargo")))
    roots = set()
    for m in set(re.findall(rb"\0(/[\w.+-]+(?:/[\w.+-]+)+)\0", data)):
        d = m.decode()
        if (d.startswith((cargo_home + "/", "/rustc/", "/rust/"))
                or re.search(r"\.[a-z]{1,4}$", d)):
            continue
        try:
            with open(os.path.join(d, "Cargo.toml")) as f:
                if 'name = "opengs-slam"' in f.read(2000):
                    roots.add(os.path.realpath(d))
        except FileNotFoundError:
            if not os.path.exists(d):
                roots.add(d)
        except OSError:
            pass
    return roots


def built_from(exe, src_root):
    """Whether all of exe's crate code (library and binary) was compiled from src_root."""
    return crate_roots(exe) == {os.path.realpath(src_root)}


def touch_sources(src_root):
    now = time.time()
    for top in ("src", "build.rs", "Cargo.toml"):
        path = os.path.join(src_root, top)
        for dirpath, _, names in os.walk(path) if os.path.isdir(path) else [("", [], [path])]:
            for n in names:
                if os.path.exists(os.path.join(dirpath, n)):
                    os.utime(os.path.join(dirpath, n), (now, now))


def build(src_root, target, features, dest, log):
    """cargo build --release --bin opengs --features F in src_root; the binary copied to dest.

    The target dir is shared with other worktrees' builds, and the crate's artifacts have the
    same names in every tree (cargo's hash leaves the path out): another tree's build can
    replace them between this build and the copy, and cargo then calls this tree's build fresh
    (its sources are older than the artifacts). So the copy is kept only when its debug info
    names src_root alone; else src_root's sources are touched and the build repeated."""
    cmd = ["cargo", "build", "--release", "--bin", "opengs", "--features", features]
    env = dict(os.environ, CARGO_TARGET_DIR=target)
    print(f"== building {src_root} ({' '.join(cmd)})", flush=True)
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    released = os.path.join(target, "release", "opengs")
    for _ in range(4):
        with open(log, "a") as lf:
            r = subprocess.run(cmd, cwd=src_root, env=env, stdout=lf, stderr=subprocess.STDOUT)
        if r.returncode != 0:
            sys.exit(f"bench: build failed in {src_root}; see {log}")
        shutil.copy2(released, dest + ".tmp")
        roots = crate_roots(dest + ".tmp")
        if roots == {os.path.realpath(src_root)}:
            os.replace(dest + ".tmp", dest)
            return dest
        print(f"   (the built opengs holds code of {sorted(roots)}: another tree's build got in; "
              "touching the sources, again)", flush=True)
        touch_sources(src_root)
    sys.exit(f"bench: could not get {src_root}'s own opengs out of {target}")


def baseline_binary(rev, target, features, out):
    """REV's opengs, built once in a git worktree and cached under target/bench/SHA-FEATURES
    (target/same_as/SHA is reused for features `cli`: scripts/same_as builds exactly that)."""
    sha = sh(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT)
    key = features.replace(",", "+")
    cached = os.path.join(target, "bench", f"{sha}-{key}", "bin", "opengs")
    same_as = os.path.join(target, "same_as", sha, "bin", "opengs")
    if os.access(cached, os.X_OK):
        return sha, cached, "cached"
    # scripts/same_as copies target/release/opengs without checking that no other tree's build
    # replaced it meanwhile: its binary is taken only when its debug info names its worktree.
    if (features == "cli" and os.access(same_as, os.X_OK)
            and built_from(same_as, os.path.join(target, "same_as", sha, "src"))):
        return sha, same_as, "cached by scripts/same_as"
    src = os.path.join(target, "bench", f"{sha}-{key}", "src")
    shutil.rmtree(src, ignore_errors=True)
    subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=False)
    sh(["git", "worktree", "add", "--force", "--detach", src, sha], cwd=ROOT)
    try:
        build(src, target, features, cached, os.path.join(out, "build-base.log"))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", src], cwd=ROOT, check=False)
    return sha, cached, "built"


_HOLDS_OUT = {}


def holds_out_test_frames(bin_path):
    """Whether this build's `opengs run` knows `--test-every` (held-out test frames, default 8):
    the benchmark's workloads are c4ac998's, which mapped every frame, so such a build runs them
    with `--test-every 0`."""
    if bin_path not in _HOLDS_OUT:
        try:
            out = subprocess.run([bin_path, "run", "--help"], capture_output=True, text=True).stdout
        except OSError:
            out = ""
        _HOLDS_OUT[bin_path] = "--test-every" in out
    return _HOLDS_OUT[bin_path]


def run_one(bin_path, args, backend, run_dir, log, timeout):
    shutil.rmtree(run_dir, ignore_errors=True)
    os.makedirs(os.path.dirname(run_dir), exist_ok=True)
    cmd = [bin_path] + args + ["--backend", backend, "--out", run_dir]
    if args and args[0] == "run" and holds_out_test_frames(bin_path):
        cmd += ["--test-every", "0"]
    t0 = time.time()
    with open(log, "w") as lf:
        try:
            rc = subprocess.run(cmd, stdout=lf, stderr=subprocess.STDOUT, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    return rc, time.time() - t0


def write_results(out, result):
    result["machine"]["load_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump(result, f, indent=2, default=str)
    md = bf.markdown(result)
    with open(os.path.join(out, "bench.md"), "w") as f:
        f.write(md)
    return md


def main():
    p = argparse.ArgumentParser(prog="scripts/bench", description=__doc__)
    p.add_argument("--baseline", metavar="REV", help="also build REV and run it alternately")
    p.add_argument("--quick", action="store_true", help="the small smoke workloads instead")
    p.add_argument("--only", metavar="REGEX", help="only workloads whose name matches")
    p.add_argument("--backend", choices=["cpu", "gpu", "auto"], default="cpu")
    p.add_argument("--out", default=os.path.join(ROOT, "bench-out"))
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--seeds", type=int, default=1,
                   help="run every workload with runtime.seed 0..N-1 (the RANSACs' seed; 0 is the "
                        "presets'), each seed --repeat times; medians are over all of them and "
                        "bench.md lists the ATE per seed")
    p.add_argument("--features", default="cli",
                   help="cargo features of both builds (defaults stay on, as in scripts/measure)")
    p.add_argument("--bin", help="use this opengs as the head build instead of building the tree")
    p.add_argument("--kitti", default=os.path.join(ROOT, "..", "shared", "data", "kitti_odometry"))
    p.add_argument("--lpips", metavar="MODEL",
                   help="also score LPIPS with this ONNX model (e.g. ../shared/models/lpips_alex.onnx; "
                        "evaluation runs after the timed pushes, so the speed figures do not change)")
    p.add_argument("--timeout", type=float, default=3600, help="seconds per opengs run")
    p.add_argument("--build-only", metavar="PATH",
                   help="build the working tree, copy its opengs to PATH and stop")
    p.add_argument("--rewrite-md", metavar="DIR",
                   help="rewrite DIR/bench.md from DIR/bench.json (no runs) and stop")
    a = p.parse_args()
    if a.rewrite_md:
        with open(os.path.join(a.rewrite_md, "bench.json")) as f:
            md = bf.markdown(json.load(f))
        with open(os.path.join(a.rewrite_md, "bench.md"), "w") as f:
            f.write(md)
        print(md)
        return
    if a.repeat < 1:
        p.error("--repeat must be >= 1")
    if a.seeds < 1:
        p.error("--seeds must be >= 1")
    target = os.path.abspath(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")))
    if a.build_only:
        dest = os.path.abspath(a.build_only)
        build(ROOT, target, a.features, dest, dest + ".build.log")
        print(f"== {dest}")
        return

    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    lists_dir = os.path.join(out, "lists")
    os.makedirs(lists_dir, exist_ok=True)
    with open(os.path.join(lists_dir, "kitti06_first10.txt"), "w") as f:
        f.write("".join(f"{i}\n" for i in range(10)))
    # Seed 0 runs without a config file, exactly as without --seeds; the others overlay one key.
    seed_args = {0: []}
    for seed in range(1, a.seeds):
        path = os.path.join(lists_dir, f"seed{seed}.toml")
        with open(path, "w") as f:
            f.write(f"[runtime]\nseed = {seed}\n")
        seed_args[seed] = ["--config", path]
    full, quick = workloads(os.path.abspath(a.kitti), lists_dir)
    chosen = quick if a.quick else full
    if a.only:
        chosen = {k: v for k, v in chosen.items() if re.search(a.only, k)}
    if not chosen:
        sys.exit("bench: no workload selected")

    result = {"started_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "argv": sys.argv[1:], "backend": a.backend, "repeat": a.repeat, "seeds": a.seeds,
              "machine": machine(),
              "builds": {}, "workloads": []}
    try:
        head_sha = sh(["git", "rev-parse", "HEAD"], cwd=ROOT)
        dirty = bool(sh(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT))
    except (OSError, subprocess.CalledProcessError):
        # A copy of the tree without its git directory (the device machine's, for one).
        head_sha, dirty = "unknown", None
    if a.bin:
        head_bin = os.path.abspath(a.bin)
    else:
        head_bin = build(ROOT, target, a.features, os.path.join(out, "bin", "head", "opengs"),
                         os.path.join(out, "build-head.log"))
    result["builds"]["head"] = {"rev": "given binary" if a.bin else "working tree", "sha": head_sha, "dirty": dirty,
                                "features": a.features, "bin": head_bin}
    sides = ["head"]
    if a.baseline:
        sha, base_bin, how = baseline_binary(a.baseline, target, a.features, out)
        result["builds"]["base"] = {"rev": a.baseline, "sha": sha, "features": a.features,
                                    "bin": base_bin, "how": how}
        sides = ["base", "head"]

    for name, (args, needs, frame_list) in chosen.items():
        if a.lpips:
            args = args + ["--lpips", os.path.abspath(a.lpips)]
        w = {"name": name, "args": args + ["--backend", a.backend], "runs": {s: [] for s in sides},
             "notes": []}
        missing = [n for n in needs if not os.path.exists(n)]
        if missing:
            w["skipped"] = f"{missing[0]} absent"
            print(f"== {name}: skipped ({missing[0]} absent)", flush=True)
            result["workloads"].append(w)
            md = write_results(out, result)
            continue
        if frame_list:
            with open(frame_list) as f:
                w["frame_list"], w["frame_list_len"] = frame_list, sum(1 for x in f if x.strip())
        turns = [(k, seed) for k in range(a.repeat) for seed in range(a.seeds)]
        for i, (k, seed) in enumerate(turns):
            # Alternate which build goes first, so that a drift in machine load does not always
            # favour the same one.
            order = sides if i % 2 == 0 else sides[::-1]
            for side in order:
                b = result["builds"][side]["bin"]
                tag = f"{side}-r{k}" + (f"-s{seed}" if a.seeds > 1 else "")
                run_dir = os.path.join(out, "runs", name, tag)
                log = run_dir + ".log"
                rc, wall = run_one(b, args + seed_args[seed], a.backend, run_dir, log, a.timeout)
                figs = bf.run_figures(run_dir, log)
                rec = {"repeat": k, "seed": seed, "rc": rc, "wall_s": round(wall, 2),
                       "dir": run_dir, "log": log}
                if figs:
                    rec.update(figs)
                else:
                    # No metrics.json (failed or cut off): the log still says which rasterizer.
                    lg = bf.parse_log(log)
                    rec["backend"], rec["backend_reason"] = lg["backend"], lg["backend_reason"]
                w["runs"][side].append(rec)
                f = (figs or {}).get("figures", {})
                print(f"== {name} {tag}: exit {rc} in {wall:.0f} s; {bf.fmt(f.get('fps'))} "
                      f"frames/s, ATE {bf.fmt(f.get('ate_rmse'), 4)}, PSNR "
                      f"{bf.fmt(f.get('psnr_db'))}", flush=True)
        w["median"] = {}
        for side in sides:
            ok = [r for r in w["runs"][side] if r.get("figures")]
            w["median"][side] = bf.median_figures(ok) if ok else None
        if a.seeds > 1:
            w["ate_by_seed"] = {side: bf.ate_by_seed(w["runs"][side]) for side in sides}
        # The settings that define the workload, as each build's runs report them.
        defs = {}
        for side in sides:
            for r in w["runs"][side]:
                if r.get("settings"):
                    s = r["settings"]
                    defs.setdefault(side, {k: s[k] for k in ("frames", "tracking_size",
                                                              "mapping_size", "eval_size",
                                                              "frames_scored", "backend")})
        w["settings"] = defs
        if "base" in defs and "head" in defs:
            for k in ("frames", "tracking_size", "mapping_size", "eval_size", "frames_scored"):
                if defs["base"][k] != defs["head"][k]:
                    note = f"{k} differs: base {bf.fmt(defs['base'][k])}, head {bf.fmt(defs['head'][k])}"
                    if k == "eval_size":
                        note += " (PSNR/SSIM must be computed at the baseline's evaluation size)"
                    w["notes"].append(note)
        if a.backend != "cpu":
            for side in sides:
                got = (defs.get(side) or {}).get("backend")
                if got and got != a.backend and a.backend != "auto":
                    w["notes"].append(f"{side} ran on the {got} rasterizer, not {a.backend}")
                why = next((r.get("settings", r).get("backend_reason") for r in w["runs"][side]
                            if r.get("settings", r).get("backend_reason")), "")
                if "software" in why or "llvmpipe" in why:
                    w["notes"].append(f"{side}: a software adapter ({why}): no GPU figures")
        if w["median"].get("base") and w["median"].get("head"):
            w["ratio"] = {k: bf.ratio(k, w["median"]["head"].get(k), w["median"]["base"].get(k))
                          for k in w["median"]["head"]}
            srcs = [{k: v for r in w["runs"][s] for k, v in (r.get("sources") or {}).items()}
                    for s in ("base", "head")]
            for k in ("track_ms", "kf_ms", "renders_per_kf"):
                if srcs[0].get(k) != srcs[1].get(k):
                    w["notes"].append(f"{k} measured differently: base {srcs[0].get(k)}, head "
                                      f"{srcs[1].get(k)}")
        result["workloads"].append(w)
        # Written after every workload, so that a run cut short still leaves what it measured.
        md = write_results(out, result)

    print(md)
    print(f"== written {out}/bench.json and {out}/bench.md")


if __name__ == "__main__":
    main()
