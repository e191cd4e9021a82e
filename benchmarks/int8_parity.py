"""int8 parity across training seeds: does every trained model quantize as well as the default one?

    python benchmarks/int8_parity.py --seeds 0 1 2 3 4           # train (or reuse) each seed, export, tabulate
    python benchmarks/int8_parity.py --seeds 0 1 2 3 4 --qat     # also quantization-aware training

For each seed, `training/fit.py --seed N` trains the sample recipe into
`<runs>/seed<N>` (an existing run with a `best.keras` is reused), then
`deploy/pipeline.py --run <run>` exports it (SavedModel, float32 and the
other formats, int8 with its float-layer selection, the parity report) and
runs the int8 model on the Middlebury photo, as the README's main command
does after training. The table has, per seed: the Keras model's AbsRel on
the val split, the int8 (and QAT int8) deltas against it, the median
relative difference of the int8 (and QAT int8) depth from the float32
depth, pixel by pixel, on the val split and on the Middlebury photo, the
latency cost of what stays float against the all-int8
model of the same network, what stays float, the depth scale factor of each
int8 file (`banet_tf.deploy.depth_scale`), the same deltas for the
integer-only file and for the int8 and integer-only files under LiteRT's
builtin kernels (no XNNPACK), and the pipeline's exit status. It is printed with the goal line, and written to
`<runs>/int8_parity.json` and `.md`. A benchmark, not a test: CI does not
run it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from banet_tf import fileio  # noqa: E402
from banet_tf.deploy.parity import BUILTIN  # noqa: E402
from banet_tf.errors import run  # noqa: E402

GOALS = {"ptq_absrel": 0.5, "ptq_d25": 1.0, "ptq_silog": 0.5, "qat_absrel": 0.3, "middlebury_pct": 2.0,
         "latency_cost": 0.10}


def _run(command: list[str], log_path: str) -> int:
    print(f"$ python {' '.join(os.path.relpath(c, ROOT) if os.path.isabs(c) else c for c in command[1:])}"
          f"  (log: {log_path})", flush=True)
    with open(log_path, "w") as log:
        return subprocess.call(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def seed_row(seed: int, runs: str, qat: bool) -> dict:
    run = os.path.join(runs, f"seed{seed}")
    if not os.path.isfile(os.path.join(run, "best.keras")):
        code = _run([sys.executable, os.path.join(ROOT, "training", "fit.py"), "--seed", str(seed), "--name",
                     f"seed{seed}", "--out", runs], os.path.join(runs, f"train_seed{seed}.log"))
        if code:
            raise SystemExit(f"training seed {seed} failed (exit {code}); see {runs}/train_seed{seed}.log")
    code = _run([sys.executable, os.path.join(ROOT, "deploy", "pipeline.py"), "--run", run,
                 *(["--qat"] if qat else [])], os.path.join(runs, f"pipeline_seed{seed}.log"))
    parity_path = os.path.join(run, "export", "parity.json")
    if not os.path.isfile(parity_path):
        raise SystemExit(f"seed {seed}: the pipeline wrote no {parity_path} (exit {code}); "
                         f"see {runs}/pipeline_seed{seed}.log")
    with open(parity_path) as f:
        parity = json.load(f)
    rows = parity["rows"]
    split = next(name for name in rows["keras"]["metrics"] if name != "middlebury")
    row = {"seed": seed, "pipeline_exit": code, "keras_absrel": rows["keras"]["metrics"][split]["absrel"]}
    for label in ("int8", "qat_int8", "integer", *(f"{fmt}{BUILTIN}" for fmt in ("int8", "integer", "qat_int8"))):
        if label in rows:
            delta = rows[label]["delta"][split]
            row[label] = {"absrel": delta["absrel"], "d25": delta["d25"], "silog": delta["silog"],
                          "middlebury_vs_float32_pct": rows[label]["middlebury_vs_float32"],
                          "split_vs_float32_pct": rows[label]["split_vs_float32"],
                          "latency_ms": rows[label]["latency_ms"],
                          "depth_scale": parity.get("depth_scale", {}).get(label, {}).get("factor")}
    selection = parity.get("int8_float_layers") or {}
    kept = [step for step in selection.get("selection", []) if step["kept"]]
    row["float_groups"] = kept[-1]["float_groups"] if kept else []
    row["latency_cost"] = selection.get("float_layers_latency_cost", 0.0)
    return row


def _within_ptq(deltas: dict) -> bool:
    return abs(deltas["absrel"]) <= GOALS["ptq_absrel"] and abs(deltas["d25"]) <= GOALS["ptq_d25"] \
        and deltas["silog"] <= GOALS["ptq_silog"]


def meets(row: dict) -> dict:
    """Which goals one seed's row meets."""
    int8 = row["int8"]
    result = {"ptq": _within_ptq(int8),
              "middlebury": int8["middlebury_vs_float32_pct"] <= GOALS["middlebury_pct"],
              "latency": row["latency_cost"] <= GOALS["latency_cost"], "pipeline": row["pipeline_exit"] == 0}
    if "integer" in row:  # the integer-only file: the same goals as int8
        result["integer"] = _within_ptq(row["integer"]) and \
            row["integer"]["middlebury_vs_float32_pct"] <= GOALS["middlebury_pct"]
    builtin = [label for label in row if isinstance(label, str) and label.endswith(BUILTIN)]
    if builtin:  # each quantized file under LiteRT's builtin kernels, against the same goals
        result["builtin_kernels"] = all(_within_ptq(row[label]) for label in builtin)
    if "qat_int8" in row:
        qat = row["qat_int8"]
        # "At least as close to float as PTQ": pixel by pixel on the val split, where a mean scale that happens
        # to move AbsRel towards the ground truth does not count as closeness.
        result["qat"] = abs(qat["absrel"]) <= GOALS["qat_absrel"] and \
            qat["split_vs_float32_pct"] <= int8["split_vs_float32_pct"]
    return result


def _factor(model_row: dict) -> str:
    """The depth scale correction folded into a model (`banet_tf.deploy.depth_scale`), or - without one."""
    factor = model_row.get("depth_scale")
    return "-" if factor is None else f"x{factor:.4f}"


def markdown(rows: list[dict]) -> str:
    qat = any("qat_int8" in row for row in rows)
    header = ["seed", "val AbsRel (Keras)", "int8 delta AbsRel", "delta d25", "delta SILog", "val vs float32",
              "Middlebury vs float32", "float beyond the tail", "latency vs all-int8", "depth scale"]
    if qat:
        header += ["QAT delta AbsRel", "QAT delta d25", "QAT delta SILog", "QAT val vs float32", "QAT depth scale"]
    others = [label for label in ("integer", f"int8{BUILTIN}", f"integer{BUILTIN}") if any(label in r for r in rows)]
    for label in others:
        header += [f"{label} delta AbsRel", "delta d25", "delta SILog", "Middlebury vs float32"]
    header += ["pipeline exit"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        int8 = row["int8"]
        cells = [str(row["seed"]), f"{row['keras_absrel']:.2f}", f"{int8['absrel']:+.2f}", f"{int8['d25']:+.2f}",
                 f"{int8['silog']:+.2f}", f"{int8['split_vs_float32_pct']:.2f} %",
                 f"{int8['middlebury_vs_float32_pct']:.2f} %",
                 ", ".join(row["float_groups"]) or "-", f"{100 * row['latency_cost']:+.1f} %", _factor(int8)]
        if qat:
            q = row.get("qat_int8")
            cells += [f"{q['absrel']:+.2f}", f"{q['d25']:+.2f}", f"{q['silog']:+.2f}",
                      f"{q['split_vs_float32_pct']:.2f} %", _factor(q)] if q else ["-"] * 5
        for label in others:
            o = row.get(label)
            cells += [f"{o['absrel']:+.2f}", f"{o['d25']:+.2f}", f"{o['silog']:+.2f}",
                      f"{o['middlebury_vs_float32_pct']:.2f} %"] if o else ["-"] * 4
        cells.append(str(row["pipeline_exit"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/int8_parity.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds (default 0-4)")
    parser.add_argument("--runs", default=os.path.join("runs", "int8_parity"),
                        help="folder of the seed runs, reused when present (default runs/int8_parity)")
    parser.add_argument("--qat", action="store_true", help="also quantization-aware training per seed")
    args = parser.parse_args(argv)
    os.makedirs(args.runs, exist_ok=True)
    rows = []
    for seed in args.seeds:
        rows.append(seed_row(seed, args.runs, args.qat))
        rows[-1]["meets"] = meets(rows[-1])
        print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    table = markdown(rows)
    goals = sorted({goal for row in rows for goal in row["meets"]})
    verdict = {goal: [row["seed"] for row in rows if not row["meets"][goal]] for goal in goals}
    line = "; ".join(f"{goal}: " + ("met by every seed" if not missed else f"missed by seeds {missed}")
                     for goal, missed in verdict.items())
    print("\n" + table)
    print(f"goals (PTQ |dAbsRel| <= {GOALS['ptq_absrel']}, |d d25| <= {GOALS['ptq_d25']}, "
          f"dSILog <= +{GOALS['ptq_silog']}; QAT |dAbsRel| <= {GOALS['qat_absrel']} and no farther "
          f"from float32 on val than PTQ; "
          f"Middlebury <= {GOALS['middlebury_pct']} %; the integer-only file and the builtin kernels' rows "
          f"within PTQ's; float layers <= {100 * GOALS['latency_cost']:.0f} % latency; "
          f"pipeline exit 0): {line}")
    fileio.write_json(os.path.join(args.runs, "int8_parity.json"), {"goals": GOALS, "rows": rows, "verdict": verdict})
    fileio.write_text(os.path.join(args.runs, "int8_parity.md"), table)
    print(f"wrote {os.path.join(args.runs, 'int8_parity.json')} and int8_parity.md")
    return 0 if not any(verdict.values()) else 1


if __name__ == "__main__":
    sys.exit(run(main))
