"""Turn pytest-benchmark JSON files into Markdown tables (one per op), with speed-ups against the torch
reference measured in the same run.

    python -m bench.report bench.json [more.json ...] > bench/RESULTS.md
"""
from __future__ import annotations

import json
import sys
from collections import defaultdict


def _fmt_ms(seconds: float) -> str:
    ms = seconds * 1e3
    return f"{ms:.3f}" if ms < 10 else f"{ms:.1f}"


def rows(paths: list[str]) -> list[dict]:
    out = []
    for path in paths:
        try:
            data = json.load(open(path))
        except (OSError, json.JSONDecodeError):
            print(f"skipping {path}: not a pytest-benchmark JSON (run cut short?)", file=sys.stderr)
            continue
        machine = data.get("machine_info", {})
        for b in data["benchmarks"]:
            info = b.get("extra_info", {})
            if "op" not in info:
                continue
            out.append({
                **info,
                "median_s": b["stats"]["median"],
                "min_s": b["stats"]["min"],
                "cpu": machine.get("cpu", {}).get("brand_raw", machine.get("processor", "")),
            })
    return out


def render(items: list[dict]) -> str:
    by_op = defaultdict(list)
    for r in items:
        by_op[r["op"]].append(r)
    lines = []
    devices = sorted({r.get("device_name") for r in items if r.get("device_name")})
    cpus = sorted({r["cpu"] for r in items if r["device"] == "cpu" and r["cpu"]})
    if devices:
        lines.append(f"CUDA device: {', '.join(devices)}.  ")
    if cpus:
        lines.append(f"CPU: {', '.join(cpus)}.")
    lines.append("")
    for op in sorted(by_op):
        group = by_op[op]
        base = {(r["case"], r["device"]): r for r in group if r["backend"] == "torch"}
        # ops whose benchmark prints a bound: also the GPU time per call and the bound (bench_poses docstring)
        bounded = any("roofline_bound_ms" in r or "device_ms" in r for r in group)
        extra_head = " device ms | roofline bound ms |" if bounded else ""
        lines.append(f"### {op}\n")
        lines.append(f"| case | device | backend | median ms | peak MiB | speed-up vs torch |{extra_head}")
        lines.append("|---|---|---|---:|---:|---:|" + ("---:|---:|" if bounded else ""))
        for r in sorted(group, key=lambda r: (r["case"], r["device"], r["backend"] != "torch", r["backend"])):
            ref = base.get((r["case"], r["device"]))
            speed = f"{ref['median_s'] / r['median_s']:.1f}x" if ref and r is not ref else ""
            mem = r.get("peak_mem_mb")
            mem_s = "" if mem is None else f"{mem:.1f}"
            extra = ""
            if bounded:
                dev, bound = r.get("device_ms"), r.get("roofline_bound_ms")
                extra = f" {'' if dev is None else f'{dev:.3g}'} | {'' if bound is None else f'{bound:.3g}'} |"
            lines.append(
                f"| {r['case']} | {r['device']} | {r['backend']} | {_fmt_ms(r['median_s'])} | {mem_s} | {speed} |"
                + extra
            )
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    print(render(rows(argv)))


if __name__ == "__main__":
    main(sys.argv[1:])
