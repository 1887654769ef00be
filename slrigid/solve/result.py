"""solve layer: the result of a solve (``CalibrationResult``, calibration.json without its
uncertainty block) and the residual statistics of a problem at given values."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..factors.reprojection import reprojection_residual
from ..geometry import inv_T
from ..graph.gauge import GaugeReport
from ..model.kinematics import scalar_joint_T
from ..model.problem import Problem
from ..model.setup import Setup
from ..stats import residual_stats

FORMAT = "slrigid-calibration/1"


def pose_dict(T: np.ndarray) -> dict:
    return {"R": np.asarray(T[:3, :3]).tolist(), "t": np.asarray(T[:3, 3]).tolist()}


@dataclass
class CalibrationResult:
    """Outcome of a solve; ``to_dict()`` is calibration.json."""

    problem: Problem
    values: dict  # key -> numpy value at the optimum
    initial: dict
    gauge: GaugeReport
    solver: dict
    residuals: dict  # "all" and per camera
    per_observation: list[dict]
    variant: str | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    graph: Any = None  # gtsam.NonlinearFactorGraph (with gauge pins)
    gtsam_values: Any = None  # gtsam.Values at the optimum
    rejected: list | None = None  # outlier rejection: the rejected corners (slrigid.driver)
    rejection: dict | None = None  # outlier rejection: settings, sigma, rounds
    #: why the local-minimum test suspects this optimum (``verdicts.residual_test``), or None
    suspect: str | None = None
    #: derived data that higher layers keep with the result (the uncertainty per sigma)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    # -------------------------------------------------------------- accessors
    @property
    def setup(self) -> Setup:
        return self.problem.setup

    def intrinsics(self, camera: str) -> dict[str, float]:
        cam = self.setup.camera(camera)
        vec = self.values[self.problem.key("intrinsics", cam.group)]
        return {n: float(x) for n, x in zip(cam.param_names, vec, strict=True)}

    def edge(self, frame: str, config: int = 0) -> np.ndarray:
        """``parent_T_frame`` at the optimum in configuration index ``config``."""
        p = self.problem
        j = self.setup.frame(frame).joint
        if j.type == "rigid":
            return self.values[p.key("rigid", frame)]
        if j.type == "casual":
            return self.values[p.key("casual", frame, config)]
        cfg = p.obs.configurations[config]
        if j.type == "fixed":
            return np.eye(4) if j.pose is None else np.asarray(j.pose)
        if j.noisy_pose:
            return self.values[p.key("measured", frame, config)]
        if j.type == "measured":
            return np.asarray(cfg.measured[frame])
        qv, sv = p.var("value", frame, config), p.var("scale", frame)
        q = self.values[qv.key] if qv else float(cfg.measured[frame])
        s = self.values[sv.key] if sv else 1.0
        return scalar_joint_T(j, q, s)

    def world_T(self, frame: str, config: int = 0) -> np.ndarray:
        T = np.eye(4)
        for f in self.setup.path_from_world(frame):
            T = T @ self.edge(f, config)
        return T

    # -------------------------------------------------------------- output
    def frames_dict(self) -> dict:
        p = self.problem
        cfgs = p.obs.configurations
        out = {}
        for f in self.setup.frames:
            j = f.joint
            entry: dict = {"parent": f.parent, "joint": j.type}
            if f.name not in p.used_configs:
                entry["note"] = "not on the path of any observation: not estimated"
                out[f.name] = entry
                continue
            if j.type == "rigid":
                entry["pose"] = pose_dict(self.values[p.key("rigid", f.name)])
            elif j.type == "casual" or j.noisy_pose:
                role = "casual" if j.type == "casual" else "measured"
                entry["poses"] = {
                    cfgs[v.config_index].id: pose_dict(self.values[v.key])
                    for v in p.variables
                    if v.role == role and v.name == f.name
                }
            elif j.is_scalar_joint:
                unit = "deg" if j.type == "revolute" else "length"
                conv = np.degrees if j.type == "revolute" else float
                vals = {
                    cfgs[v.config_index].id: float(conv(self.values[v.key]))
                    for v in p.variables
                    if v.role == "value" and v.name == f.name
                }
                if vals:
                    entry[f"values_{unit}"] = vals
                sv = p.var("scale", f.name)
                if sv is not None:
                    entry["scale"] = float(self.values[sv.key])
                if not vals and sv is None:
                    entry["note"] = "known: nothing estimated"
            else:
                entry["note"] = "known: nothing estimated"
            out[f.name] = entry
        return out

    def cameras_dict(self) -> dict:
        out = {}
        for cam in self.setup.cameras:
            out[cam.name] = {
                "model": cam.model,
                "frame": cam.frame,
                "image_size": list(cam.image_size),
                "intrinsics_group": cam.group,
                "intrinsics": self.intrinsics(cam.name),
                "fixed": list(cam.fix),
            }
        return out

    def to_dict(self) -> dict:
        """calibration.json without its ``uncertainty`` block (the analysis layer adds it:
        ``slrigid.analysis.uncertainty.calibration_dict``)."""
        p = self.problem
        return {
            "format": FORMAT,
            "setup": p.setup.name,
            "variant": self.variant or "base",
            "unit": p.setup.unit,
            "cameras": self.cameras_dict(),
            "frames": self.frames_dict(),
            "residuals": self.residuals,
            "per_observation": self.per_observation,
            "solver": self.solver,
            "gauge": self.gauge.to_dict(),
            "n_free_parameters": p.n_free_parameters(),
            "n_residuals": 2 * p.obs.n_points,
            "notes": list(self.notes),
            "warnings": list(self.warnings),
            **({} if self.rejected is None else
               {"rejected": self.rejected, "outlier_rejection": self.rejection}),
        }

    def summary(self) -> str:
        """A short text a person can read."""
        lines = [f"slrigid: {self.setup.name} ({self.variant or 'base'})"]
        lines.append(f"  {'camera':<16} {'points':>7} {'RMS/coord px':>13} {'RMS/point px':>13}")
        for name, st in self.residuals.items():
            lines.append(
                f"  {name:<16} {st['n_points']:>7} {st['rms_px_per_coordinate']:>13.5f} "
                f"{st['rms_px_per_point']:>13.5f}"
            )
        s = self.solver
        lines.append(
            f"  LM: {s['iterations']} iterations, {s['termination']}, error {s['initial_error']:.6g}"
            f" -> {s['final_error']:.6g}, {s['seconds']:.3f} s"
        )
        for ln in self.gauge.lines():
            lines.append(f"  gauge: {ln}")
        for n in self.notes:
            lines.append(f"  note: {n}")
        if self.rejection is not None:
            r = self.rejection
            lines.append(f"  outlier rejection: {r['n_rejected']} of {r['n_corners']} corners beyond "
                         f"{r['threshold_px_per_point']:.4g} px ({r['rounds']} rounds)")
        for w in self.warnings:
            lines.append(f"  WARNING: {w}")
        return "\n".join(lines)


def evaluate_residuals(problem: Problem, specs, values: dict):
    """Residual statistics: all, per camera, and per observation."""
    per_cam: dict[str, list] = {c.name: [] for c in problem.setup.cameras}
    per_obs = []
    allr = []
    for ref, spec in zip(problem.refs, specs, strict=True):
        vals = {k: values[k] for k in spec.keys}
        e, _ = reprojection_residual(spec, vals, want_jac=False)
        per_cam[ref.camera].append(e)
        allr.append(e)
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        st = residual_stats(e)
        per_obs.append(
            {
                "configuration": problem.obs.configurations[ref.config].id,
                "camera": ref.camera,
                "target": ref.target,
                "image": ob.image,
                "n_points": st["n_points"],
                "rms_px_per_coordinate": st["rms_px_per_coordinate"],
                "max_abs_px_per_coordinate": st["max_abs_px_per_coordinate"],
            }
        )
    out = {"all": residual_stats(np.concatenate(allr))}
    for name, es in per_cam.items():
        if es:
            out[name] = residual_stats(np.concatenate(es))
    return out, per_obs


def camera_T_target(result: CalibrationResult, config: int, camera: str, target: str):
    """Predicted ``camera_T_target`` at the optimum (numpy 4x4)."""
    s = result.setup
    return inv_T(result.world_T(s.camera(camera).frame, config)) @ result.world_T(
        s.target(target).frame, config
    )
