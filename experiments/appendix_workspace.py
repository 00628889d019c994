"""The paper's appendix: convergence across the reachable workspace (Table A.7).

    python experiments/appendix_workspace.py --plot out/workspace.png

1. Grid the controlled coordinates (x, y, z, yaw = 0), solve the statics, keep the poses whose
   tensions are all within the robot file's bounds (10-200 N): the reachable workspace.
2. Cable lengths and attitude at those poses with uniform errors of bounds 4 cm (lengths),
   1 deg (roll, pitch), 3 deg (yaw) (``data/errors/appendix_uniform.toml``).
3. DK with sensor set li, Algorithm 2 with thresholds equal to the bounds and weights from
   the uniform variances (b^2 / 3), from guesses 10 cm and 20 deg off the truth.
4. Position and orientation errors, next to the paper's Table A.7.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter

import gtsam
import numpy as np

from cablepose.solvers.batch import solve_batch
from cablepose.io.estimates import error_summary, pose_errors
from cablepose.models.measurements import predict
from cablepose.models.robot import load_robot
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, xyz_rpy_from_pose
from cablepose.sim.errors import apply_errors, load_errors
from cablepose.sim.statics import solve_statics
from cablepose.sim.trajectories import workspace_grid
from cablepose.solvers.termination import set_b

PAPER = {"count": 85262, "mean_pos_cm": 3.84, "max_pos_cm": 25.21, "mean_ori_deg": 1.66, "max_ori_deg": 3.38}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--step", type=float, default=0.04, help="grid step in m (default 0.04)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=None)
    args = ap.parse_args()
    robot = load_robot()
    t0 = time.perf_counter()
    xs = np.arange(-1.0, 1.0 + 1e-9, args.step)
    zs = np.arange(0.0, 1.7 + 1e-9, args.step)
    grid = workspace_grid(xs, xs, zs, [0.0])
    st = solve_statics(robot, grid)
    ws = st.in_workspace(robot)
    X = st.xyz_rpy[ws]
    print(f"grid of {len(grid)} poses (step {args.step} m, yaw 0): {ws.sum()} reachable with tensions in "
          f"{robot.tension_min_n:g}-{robot.tension_max_n:g} N (paper: {PAPER['count']}) [{time.perf_counter() - t0:.1f} s]")
    clean = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    cfg = load_errors(robot, "appendix_uniform")
    Z = apply_errors(robot, cfg, np.arange(len(X), dtype=float), clean, None, args.seed)
    bounds = np.concatenate([np.full(4, 0.04), np.full(4, np.nan), np.deg2rad([1.0, 1.0, 3.0])])
    std = bounds / np.sqrt(3)
    est_robot = dataclasses.replace(robot, length_std_m=std[:4], attitude_std_rad=std[8:])
    thr = np.where(np.isfinite(bounds), bounds, 1.0)
    term = set_b(est_robot, thresholds=thr)
    rng = np.random.default_rng(args.seed + 1)
    guesses = np.empty_like(X)
    for i, x in enumerate(X):
        T = pose_from_xyz_rpy(x)
        d = rng.normal(size=3)
        a = rng.normal(size=3)
        R = T.rotation().compose(gtsam.Rot3.Expmap(np.deg2rad(20) * a / np.linalg.norm(a)))
        guesses[i] = xyz_rpy_from_pose(gtsam.Pose3(R, T.translation() + 0.10 * d / np.linalg.norm(d)))
    t1 = time.perf_counter()
    res = solve_batch(est_robot, Z, term, guesses, sensors="li")
    ok = res.ok
    s = error_summary(res.xyz_rpy, X)
    print(f"DK li, Alg. 2 (thresholds = error bounds), {len(X)} poses in {time.perf_counter() - t1:.2f} s: "
          f"{ok.sum()} solved ({100 * ok.mean():.2f}%); statuses {dict(Counter(x.value for x in res.status))}")
    print(f"{'':22s} {'ours':>8s} {'paper':>8s}")
    for k, label in (("mean_pos_cm", "mean position [cm]"), ("max_pos_cm", "max position [cm]"),
                     ("mean_ori_deg", "mean orientation [deg]"), ("max_ori_deg", "max orientation [deg]")):
        print(f"{label:22s} {s[k]:8.2f} {PAPER[k]:8.2f}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        pos, _ = pose_errors(res.xyz_rpy, X)
        fig = plt.figure(figsize=(8, 6))
        ax = fig.add_subplot(projection="3d")
        sc = ax.scatter(X[ok, 0], X[ok, 1], X[ok, 2], c=100 * pos[ok], s=2, cmap="viridis")
        fig.colorbar(sc, label="position error [cm]")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title("li, uniform errors, Alg. 2: position error over the reachable workspace")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
