"""`radiance eval RUN`: PSNR/SSIM on held-out views, eval.json and renders/ in the run directory.

Parses options only; scoring is in radiance.evaluation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from radiance.evaluation import EVAL_FILE, evaluate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run directory written by `radiance train`")
    p.add_argument("--checkpoint", type=Path, help="score this checkpoint instead of the run's latest")
    p.add_argument("--no-renders", action="store_true", help="skip the side-by-side PNGs")
    p.add_argument("--out-name", default=EVAL_FILE, help=f"result file inside RUN (default {EVAL_FILE})")
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    p.add_argument("--max-views", type=int, help="score only the first K held-out views (quick looks)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line (for services)")


def run(args: argparse.Namespace) -> int:
    result = evaluate(args.run, checkpoint=args.checkpoint, write_renders=not args.no_renders,
                      out_name=args.out_name, threads=args.threads, max_views=args.max_views)
    if args.json:
        print(json.dumps({"eval": str(args.run / args.out_name), "psnr": result["psnr"], "ssim": result["ssim"],
                          "n_views": result["n_views"], "step": result["step"]}))
        return 0
    print(f"{result['model']} step {result['step']}: PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.4f} "
          f"over {result['n_views']} held-out views -> {args.run / args.out_name}")
    return 0
