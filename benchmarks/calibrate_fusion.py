"""Which dynamic-check levels keep the most right points for a set of weights: the DTU levels
against a grid of linear ones, on held-out scenes with exact depth.

Each scene of ``--data`` (MVSNet layout with ``depth_gt/``, as ``etmvs synth`` writes it) gets
depth maps from each checkpoint, as ``etmvs depth`` makes them (the card's hypotheses), which
are then fused with every rule of :data:`etmvs_cli.fusion.calibration.RULE_GRID`. Printed per
checkpoint and rule: the share of pixels with a true depth that fusion keeps, the share of those
within 1 %, and the rule :func:`~etmvs_cli.fusion.calibration.choose_rule` picks, with the
``"fusion_rule"`` card entry that makes fusion use it. Never run it on real images with ground
truth (those are for evaluation only)::

    python benchmarks/calibrate_fusion.py --data data/calib512 [--weights CKPT] [--compare CKPT ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from etmvs_cli.depth import DepthOptions, resolve_weights, run_depth  # noqa: E402
from etmvs_cli.fusion.calibration import DTU_RULE, RULE_GRID, choose_rule, format_scores, score_rules  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="folder of MVSNet-layout scenes with depth_gt/")
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the bundled weights)")
    parser.add_argument("--compare", type=Path, action="append", default=[], help="more checkpoints (repeatable)")
    parser.add_argument("--num-views", type=int, default=5, help="views per depth estimate")
    parser.add_argument("--max-width", type=int, default=640)
    parser.add_argument("--max-height", type=int, default=512)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    scenes = sorted(p for p in args.data.iterdir() if (p / "pair.txt").is_file() and (p / "depth_gt").is_dir())
    if not scenes:
        raise SystemExit(f"{args.data}: no scene with pair.txt and depth_gt/")
    for checkpoint in [resolve_weights(args.weights), *args.compare]:
        with tempfile.TemporaryDirectory() as tmp:
            started = time.perf_counter()
            workspaces = []
            for scene in scenes:
                out = Path(tmp) / scene.name
                run_depth(scene, out, DepthOptions(weights=checkpoint, num_views=args.num_views, device=args.device,
                                                   max_width=args.max_width, max_height=args.max_height))
                workspaces.append((out, scene / "depth_gt"))
            depth_s = time.perf_counter() - started
            scores = score_rules(workspaces, RULE_GRID, device=args.device)
            fuse_s = time.perf_counter() - started - depth_s
        chosen = choose_rule(scores)
        print(f"\n{checkpoint}: {len(scenes)} scenes, depth {depth_s:.0f} s, {len(RULE_GRID)} rules fused in "
              f"{fuse_s:.0f} s")
        print(format_scores(scores, chosen))
        base, best = scores[DTU_RULE], scores[chosen]
        print(f"chosen: {chosen}: keeps {best.kept_share:.4f} of the pixels ({best.kept_share / max(base.kept_share, 1e-12):.2f}x "
              f"the DTU levels' {base.kept_share:.4f}), {best.precision:.4f} of them within 1 % "
              f"(DTU levels {base.precision:.4f})")
        print("card entry: " + json.dumps({"fusion_rule": RULE_GRID[chosen]}))


if __name__ == "__main__":
    main()
