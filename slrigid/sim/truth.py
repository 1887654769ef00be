"""sim layer: variable values from a synthetic rig's ``truth.json``, and perturbed starts."""

from __future__ import annotations

import numpy as np

from ..geometry import make_T, rot_axis_angle
from ..model.problem import Problem


def _pose(d: dict) -> np.ndarray:
    return make_T(np.asarray(d["R"], float), np.asarray(d["t"], float))


def values_from_truth(problem: Problem, truth: dict) -> dict:
    """``key -> numpy value`` of every variable of ``problem`` at the truth."""
    out: dict = {}
    cfgs = problem.obs.configurations
    for v in problem.variables:
        if v.role == "rigid":
            out[v.key] = _pose(truth["frames"][v.name]["pose"])
        elif v.role == "casual":
            assert v.config is not None  # a per-configuration variable
            out[v.key] = _pose(truth["frames"][v.name]["poses"][cfgs[v.config].id])
        elif v.role == "intrinsics":
            cam = problem.setup.groups()[v.name][0]
            intr = truth["intrinsics"].get(v.name) or truth["intrinsics"][cam.name]
            out[v.key] = np.array([float(intr.get(n, 0.0)) for n in cam.param_names])
        elif v.role == "measured":  # the exact pose if the truth has it, else the measured one
            poses = truth["frames"].get(v.name, {}).get("poses")
            cid = cfgs[v.config_index].id
            out[v.key] = (_pose(poses[cid]) if poses is not None
                          else np.asarray(cfgs[v.config_index].measured[v.name], float))
        elif v.role == "value":
            assert v.config is not None  # a per-configuration variable
            fr = truth["frames"].get(v.name, {})
            vals = fr.get("values")
            if vals is not None:
                x = float(vals[cfgs[v.config].id])
                j = problem.setup.frame(v.name).joint
                out[v.key] = np.radians(x) if j.type == "revolute" else x
            else:
                out[v.key] = float(cfgs[v.config].measured[v.name])
        elif v.role == "scale":
            out[v.key] = float(truth["frames"].get(v.name, {}).get("scale", 1.0))
    return out


def perturb(problem: Problem, values: dict, rng, rot_deg: float, trans: float,
            focal_rel: float = 0.05, center_px: float = 5.0) -> dict:
    """Perturb poses by ``rot_deg`` about a random axis and ``trans`` in a random direction;
    focal lengths by ``focal_rel`` (relative), principal point by ``center_px``; joint
    values by ``rot_deg``. Fixed intrinsics entries stay as they are."""
    out = dict(values)
    for v in problem.variables:
        x = values[v.key]
        if v.kind == "pose":
            a = rng.normal(size=3)
            a /= np.linalg.norm(a)
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            R = rot_axis_angle(a, np.radians(rot_deg)) @ x[:3, :3]
            out[v.key] = make_T(R, x[:3, 3] + trans * d)
        elif v.role == "intrinsics":
            cam = problem.setup.groups()[v.name][0]
            y = np.array(x, float)
            for i, n in enumerate(cam.param_names):
                if n in cam.fix:
                    continue
                if n in ("fx", "fy"):
                    y[i] *= 1 + focal_rel * rng.choice([-1, 1])
                elif n in ("cx", "cy"):
                    y[i] += center_px * rng.choice([-1, 1])
                else:
                    y[i] += 0.01 * rng.normal()
            out[v.key] = y
        elif v.role == "value":
            out[v.key] = x + np.radians(rot_deg) * rng.choice([-1, 1])
        elif v.role == "scale":
            out[v.key] = x * (1 + 0.01 * rng.choice([-1, 1]))
    return out
