"""`training/evaluate.py`: the paper's table row for a trained model.

    python training/evaluate.py --run runs/kitti_full_mobilenet_v2
    python training/evaluate.py --model best.keras --dataset kitti --data-root /data/kitti --split val_selection

Writes `evaluation.json` and `evaluation.md`: parameters in millions, ms per
image (Keras, this machine), and the nine KITTI-devkit metrics, beside the
paper's row for the same variant and dataset (Tables I-IV, `banet_tf.paper`).

TensorFlow and the model load inside `main`, once the arguments are checked, so that `--help` and argument
errors are immediate.
"""

from __future__ import annotations

import argparse
import os
import sys

from banet_tf import fileio
from banet_tf.commands import prog
from banet_tf.errors import run
from banet_tf.metrics import METRIC_NAMES


def paper_row(dataset: str, scene_type: str, variant: str) -> tuple[str, dict, str] | None:
    """The paper's row of `variant` on `dataset`: `(label, row, table title)`, or None."""
    from banet_tf.paper import table_for

    table = table_for(dataset, scene_type)
    if table is None:
        return None
    return f"paper, BANet-{variant.capitalize()}, {table.title.split(': ')[1]}", table.rows[variant], table.title


def table_markdown(rows: dict[str, dict]) -> str:
    names = ["params_m", "ms_per_image", *METRIC_NAMES]
    header = "| model | " + " | ".join(names) + " |"
    lines = [header, "|" + "---|" * (len(names) + 1)]
    for label, row in rows.items():
        cells = [("-" if row.get(n) is None else f"{row[n]:.2f}") for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog=prog("python training/evaluate.py"), description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="a run folder of training/fit.py: its best.keras on its validation split")
    parser.add_argument("--model", help="a .keras model (with --dataset and --data-root)")
    parser.add_argument("--dataset", choices=("kitti", "diode", "csv"), help="dataset layout (with --model)")
    parser.add_argument("--data-root", help="dataset folder (with --model)")
    parser.add_argument("--split",
                        help="split to evaluate (default: the run's validation split, else val_selection/val)")
    parser.add_argument("--scene-type", default="all", help="DIODE scene type (with --model)")
    parser.add_argument("--downsample", type=int,
                        help="input half-sampling factor (with --model; default: the smallest that fits the model's "
                        "input, 2 for the paper's KITTI 352x1216 crops at 192x608 and DIODE 768x1024 at 384x512)")
    parser.add_argument("--max-samples", type=int,
                        help="evaluate the first N samples of the split only (default: the whole split)")
    parser.add_argument("--batch-size", type=int, default=4, help="evaluation batch size (default 4)")
    parser.add_argument("--out", help="folder for evaluation.json/.md (default: the run folder or the model's)")
    args = parser.parse_args(argv)
    if bool(args.run) == bool(args.model):
        parser.error("give either --run DIR or --model FILE.keras")
    if args.max_samples is not None and args.max_samples < 1:
        parser.error(f"--max-samples must be a positive count, got {args.max_samples}")
    return parser, args


def _sources(parser, args):
    """`(model, model_path, data config, split, out folder)` of `--run` or of `--model` with its dataset flags."""
    from banet_tf.config import DataConfig, from_dict, read_run_config, run_setting
    from banet_tf.models.estimator import load_model
    from banet_tf.training.evaluation import data_config_for_model, default_eval_split

    if args.run:
        config_path = os.path.join(args.run, "config.json")
        if not os.path.isfile(config_path):
            parser.error(f"{args.run} is not a run folder: no config.json")
        saved = read_run_config(config_path)
        model_path = os.path.join(args.run, "best.keras")
        if not os.path.isfile(model_path):
            parser.error(f"model file not found: {model_path}")
        data = from_dict(DataConfig, saved["data"])
        val = args.split or run_setting(saved, "train", "val_split", config_path)
        return load_model(model_path), model_path, data, val, args.out or args.run
    if not (args.dataset and args.data_root):
        parser.error("--model needs --dataset and --data-root")
    if not os.path.isfile(args.model):
        parser.error(f"model file not found: {args.model}")
    model = load_model(args.model)
    data = data_config_for_model(model, args.dataset, args.data_root, args.scene_type, args.downsample)
    return (model, args.model, data, args.split or default_eval_split(args.dataset),
            args.out or os.path.dirname(os.path.abspath(args.model)))


def main(argv=None) -> int:
    parser, args = parse_args(argv)
    from banet_tf.data.pipeline import build_dataset, naming_bad_files
    from banet_tf.data.registry import index_dataset
    from banet_tf.summary import summarize
    from banet_tf.training.evaluation import evaluate

    model, model_path, data, split, out = _sources(parser, args)
    index = index_dataset(data, split).head(args.max_samples)
    with naming_bad_files(index):
        result = evaluate(model, build_dataset(index, data, "eval", args.batch_size))
    row = {"params_m": summarize(model)["parameters"]["trainable"] / 1e6, "ms_per_image": result["ms_per_image"],
           **result["metrics"]}
    paper = paper_row(data.dataset, data.scene_type, model.variant)
    report = {"model": os.path.abspath(model_path), "dataset": data.dataset, "split": index.split,
              "images": result["images"], "row": row,
              "paper": None if paper is None else {"label": paper[0], "table": paper[2], "row": paper[1]}}
    fileio.write_json(os.path.join(out, "evaluation.json"), report)
    rows = {os.path.basename(os.path.dirname(os.path.abspath(model_path))) or "model": row}
    if paper is not None:
        # The paper's time is on a GPU (RTX 2080 Ti), not comparable with ms per image here.
        rows[paper[0]] = {k: v for k, v in paper[1].items() if k != "ms"}
    markdown = table_markdown(rows)
    if paper is not None:
        markdown += (f"\nThe paper's row is {paper[2]}; it timed {paper[1]['ms']:.0f} ms per image on an "
                     "RTX 2080 Ti GPU.\n")
    fileio.write_text(os.path.join(out, "evaluation.md"), markdown)
    print(markdown, end="")
    print(f"wrote {os.path.join(out, 'evaluation.json')} and evaluation.md "
          f"({result['images']} images of {index.split})")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
