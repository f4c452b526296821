#!/usr/bin/env python3
"""Turns the metrics.json files that scripts/measure wrote into one markdown table (stdout).

Standard library only. A run whose metrics.json is missing (it failed) is listed as failed, never
left out, so the table cannot look better than the runs were.
"""
import json
import os
import sys


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def step_band(spread):
    # Estimated / true step length per frame (after the Sim(3) scale): the band the unseen-road
    # targets ask for is 0.85-1.15.
    if not spread:
        return "-"
    return f"{spread['p10']:.2f}-{spread['p90']:.2f}"


def main(out_dir):
    names = sorted(
        d for d in os.listdir(out_dir) if os.path.isdir(os.path.join(out_dir, d))
    )
    rows = [
        "| run | frames | ok / weak / lost / init | ATE all [m or units] | CV baseline ATE | "
        "ATE / CV | RPE t | step ratio p10-p90 | PSNR | PSNR no sky | SSIM | LPIPS | scored | Gaussians | frames/s | peak RSS MiB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        path = os.path.join(out_dir, name, "metrics.json")
        if not os.path.exists(path):
            rows.append(f"| {name} | FAILED (no metrics.json; see {name}.log) |" + " |" * 14)
            continue
        with open(path) as f:
            m = json.load(f)
        s = m.get("states", {})
        ate = (m.get("ate_all") or {}).get("rmse")
        cv = (m.get("ate_constant_velocity") or {}).get("rmse")
        ratio = ate / cv if ate is not None and cv else None
        rss = m.get("peak_rss_bytes")
        states = (
            f"{s.get('ok', 0)} / {s.get('weak', 0)} / {s.get('lost', 0)} / "
            f"{s.get('initializing', 0)}"
        )
        if s.get("external"):
            states = f"external {s['external']}"
        rows.append(
            "| "
            + " | ".join(
                [
                    name,
                    str(m.get("frames")),
                    states,
                    fmt(ate, ".3f"),
                    fmt(cv, ".3f"),
                    fmt(ratio, ".2f"),
                    fmt(m.get("rpe_translation_rmse"), ".3f"),
                    step_band(m.get("step_scale_ratio")),
                    fmt(m.get("psnr_db"), ".1f"),
                    fmt(m.get("psnr_no_sky_db"), ".1f"),
                    fmt(m.get("ssim"), ".3f"),
                    fmt(m.get("lpips"), ".3f"),
                    str(m.get("frames_scored")),
                    str(m.get("gaussians")),
                    fmt(m.get("frames_per_second"), ".2f"),
                    fmt(rss / 2**20 if rss else None, ".0f"),
                ]
            )
            + " |"
        )
    print("\n".join(rows))
    # Runs with held-out test frames (`--test-every N`): their scores apart, at the tracked and at
    # the true pose, beside the paper's non-keyframe protocol of the same run.
    tests = []
    for name in names:
        path = os.path.join(out_dir, name, "metrics.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            m = json.load(f)
        if not m.get("test_every"):
            continue
        t, tt, nk = m.get("test") or {}, m.get("test_true_pose") or {}, m.get("non_keyframes") or {}
        r = m.get("final_refinement") or {}
        tests.append(
            f"| {name} | {m['test_every']} | {t.get('frames', 0)} | {fmt(t.get('psnr_db'), '.2f')} | "
            f"{fmt(t.get('psnr_no_sky_db'), '.2f')} | {fmt(t.get('ssim'), '.3f')} | "
            f"{fmt(t.get('lpips'), '.3f')} | {fmt(tt.get('psnr_db'), '.2f')} | "
            f"{nk.get('frames', 0)} | {fmt(nk.get('psnr_db'), '.2f')} | "
            f"{r.get('iterations', 0)} in {fmt(r.get('seconds'), '.1f')} s |"
        )
    if tests:
        print(
            "\n| run | test every | test frames | PSNR (tracked pose) | no sky | SSIM | LPIPS | "
            "PSNR (true pose) | non-keyframes | their PSNR | colour refinement |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|"
        )
        print("\n".join(tests))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "measure-out")
