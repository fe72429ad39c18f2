"""Run the Tanks and Temples toolbox (written for open3d 0.9) on current open3d.

Usage::

    python benchmarks/tnt_toolbox_shim.py TOOLBOX_DIR --dataset-dir SCENE_DIR --traj-path TRAJ.log \\
        --ply-path RECON.ply --out-dir OUT [--seed 0]

open3d 0.10 moved ``o3d.registration`` to ``o3d.pipelines.registration`` and changed the RANSAC
call (a list of correspondence checkers before the criteria; criteria of ``max_iteration`` and
``confidence`` instead of ``max_iteration`` and ``max_validation``). This script puts an
``o3d.registration`` module with the old names in place, seeds open3d's random generator (the
RANSAC is otherwise unrepeatable), runs the toolbox's ``run_evaluation`` unchanged and prints one
JSON line: its precision, recall and F-score (read back from the ``.prf_tau_plotstr.txt`` file it
writes), its seconds and the process's peak resident memory. It needs matplotlib, which the
toolbox imports.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import types
from pathlib import Path

import numpy as np
import open3d as o3d

_NEW = o3d.pipelines.registration


class _OldRANSACConvergenceCriteria:
    """open3d 0.9's criteria: attributes ``max_iteration`` and ``max_validation``."""

    def __init__(self, max_iteration: int = 1000, max_validation: int = 1000):
        self.max_iteration = max_iteration
        self.max_validation = max_validation


def _old_ransac_based_on_correspondence(source, target, corres, max_correspondence_distance,
                                        estimation_method=None, ransac_n=6, criteria=None):
    """The 0.9 signature onto the current one: no checkers; ``max_validation`` has no counterpart,
    the current default confidence (0.999) ends the loop instead."""
    criteria = criteria or _OldRANSACConvergenceCriteria()
    estimation_method = estimation_method or _NEW.TransformationEstimationPointToPoint(False)
    return _NEW.registration_ransac_based_on_correspondence(
        source, target, corres, max_correspondence_distance, estimation_method, ransac_n, [],
        _NEW.RANSACConvergenceCriteria(criteria.max_iteration, 0.999))


def install_registration_module() -> None:
    """Make ``o3d.registration`` what open3d 0.9 had under that name."""
    module = types.ModuleType("open3d.registration")
    for name in ("registration_icp", "TransformationEstimationPointToPoint", "TransformationEstimationPointToPlane",
                 "ICPConvergenceCriteria", "RegistrationResult", "evaluate_registration"):
        setattr(module, name, getattr(_NEW, name))
    module.RANSACConvergenceCriteria = _OldRANSACConvergenceCriteria
    module.registration_ransac_based_on_correspondence = _old_ransac_based_on_correspondence
    o3d.registration = module
    sys.modules["open3d.registration"] = module


def run_toolbox(toolbox: Path, dataset_dir: Path, traj_path: Path, ply_path: Path, out_dir: Path,
                seed: int = 0) -> dict:
    install_registration_module()
    sys.path.insert(0, str(toolbox))
    import matplotlib

    matplotlib.use("Agg")
    from run import run_evaluation  # the toolbox's entry point

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    o3d.utility.random.seed(seed)
    started = time.perf_counter()
    run_evaluation(str(dataset_dir), str(traj_path), str(ply_path), str(out_dir))
    seconds = time.perf_counter() - started
    scene = Path(dataset_dir).resolve().name
    precision, recall, fscore, tau, _ = np.loadtxt(Path(out_dir) / f"{scene}.prf_tau_plotstr.txt")
    return {"scene": scene, "tau": float(tau), "precision": float(precision), "recall": float(recall),
            "fscore": float(fscore), "seconds": round(seconds, 3),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("toolbox", type=Path, help="the toolbox's folder (run.py, registration.py, ...)")
    parser.add_argument("--dataset-dir", type=Path, required=True)
    parser.add_argument("--traj-path", type=Path, required=True)
    parser.add_argument("--ply-path", type=Path, required=True)
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    result = run_toolbox(args.toolbox, args.dataset_dir, args.traj_path, args.ply_path, args.out_dir, args.seed)
    sys.stdout.flush()
    print("TOOLBOX_RESULT " + json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
