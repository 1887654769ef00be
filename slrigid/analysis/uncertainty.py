"""analysis layer: uncertainty of a calibration: noise level, marginals, relative poses,
projection.

Everything is computed at the optimum of a :class:`slrigid.solve.CalibrationResult`,
in the first-order (Gauss-Newton) approximation, with ``gtsam.Marginals`` on the
solve's factor graph. docs/uncertainty.md has the definitions and the checks.

Noise level
    ``sigma^2 = SSR / (2N - n_eff)`` (degrees-of-freedom correction), ``SSR`` the sum of
    the squared pixel residuals of the ``N`` corners, ``n_eff = n_free_parameters -
    gauge dof (+ number of encoder-prior rows)``: the rank of the data Jacobian. The
    reprojection factors have sigma 1 px, so the covariances of the graph are scaled by
    ``sigma^2`` unless the caller gives ``sigma``.

Parametrisation of what is reported
    * intrinsics: the parameter vector (fixed entries: sigma 0);
    * a pose ``parent_T_child`` (or ``A_T_B``): the 6-vector ``[dtheta, dt]`` in the
      *parent* (``A``) frame, where the perturbed rotation is ``Exp(dtheta) R`` and the
      perturbed translation ``t + dt`` (``t`` = position of the child origin in the
      parent). Rotation sigmas are reported in degrees, translations in the length unit.
      From GTSAM's right tangent ``xi`` (``X Exp(xi)``): ``[dtheta, dt] = [R w, R v]``;
    * joint values: degrees (revolute) or length unit (prismatic); gains: unitless.

Gauge
    The gauge directions are pinned in the graph by priors of sigma 1e-6 (relative). A
    quantity is *gauge-invariant* when no gauge motion changes it (intrinsics, poses
    between cameras and targets); its covariance does not depend on the pins. For any
    other quantity (e.g. the absolute pose of a frame the gauge moves) the covariance is
    that of the pinned convention: each reported pose says ``gauge_invariant`` and, if
    not, the directions that are convention. The gauge basis is computed numerically
    from the data Jacobian (``N = [I; -H_bb^-1 H_ba]`` over the pinned coordinates).

Projection uncertainty (per camera, mrcal-style, any tree)
    A pixel ``q`` is unprojected with the estimated intrinsics to a point ``p`` in the
    camera frame at range ``distance`` (``|p| = distance``), or to a direction (at
    infinity). The point is held fixed in the frames of the *targets that camera
    observed*: for every observation ``a`` of the camera (configuration, target),
    ``p_a = inv(camera_T_target_a) p`` is fixed in target ``a``'s frame. With perturbed
    parameters the point comes back as the mean ``p' = mean_a camera_T_target_a' p_a``
    and is projected with the perturbed intrinsics. ``sigma`` is the 1-sigma spread of
    that projection: the square root of the largest eigenvalue of its 2x2 covariance
    (mrcal's worst direction). Camera and target frames never move under a gauge
    motion, so the result is gauge-invariant. At infinity only the rotations act. This
    is mrcal's "mean of the frames" definition with the chain of the tree in place of a
    single extrinsics transform.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..factors.chain import Term, chain_keys, evaluate_chain, simplify
from ..factors.lens import get_model
from ..factors.priors import pose_pin_residual
from ..factors.reprojection import reprojection_residual
from ..geometry import skew_stack
from ..graph.build import build_graph, pose_prior_sigmas
from ..model.setup import WORLD
from ..solve.result import CalibrationResult, camera_T_target
from .schur import SchurCovariance

#: Column-vector order of a reported pose: rotation in the parent frame, then translation.
POSE_COMPONENTS = ("rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z")


# ---------------------------------------------------------------------- helpers
def _free_mask(problem, v) -> np.ndarray:
    """Which tangent entries of a variable are estimated (fixed intrinsics are not)."""
    if v.role != "intrinsics":
        return np.ones(v.dim, dtype=bool)
    cam = problem.setup.groups()[v.name][0]
    return np.array([n not in cam.fix for n in cam.param_names], dtype=bool)


def _block_R(R: np.ndarray) -> np.ndarray:
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    return B


def _scene_size(result) -> float:
    """Median camera-target distance at the optimum (length unit), for unit scaling."""
    p = result.problem
    d = []
    for ref in p.refs[:200]:
        ob = p.obs.configurations[ref.config].observations[ref.index]
        T = camera_T_target(result, ref.config, ref.camera, ref.target)
        c = T[:3, :3] @ np.mean(ob.target_points, axis=0) + T[:3, 3]
        d.append(np.linalg.norm(c))
    return float(np.median(d)) if d else 1.0


def _deg(x):
    return np.degrees(x)




def unproject(model, params: np.ndarray, uv: np.ndarray, iterations: int = 50) -> np.ndarray:
    """Points ``(x, y, 1)`` (N, 3) in the camera frame that project to pixels ``uv``.

    Newton's method on ``project(params, (x, y, 1)) = uv`` from the undistorted pinhole
    guess; works for any lens model of ``factors.lens`` (in front of the camera).
    """
    fx, fy, s, cx, cy = params[:5]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - s * y) / fx
    P = np.column_stack([x, y, np.ones(len(x))])
    for _ in range(iterations):
        q, _, Jx = model.project(params, P, want_jac=True)
        r = q - uv
        a, b, c, d = Jx[:, 0, 0], Jx[:, 0, 1], Jx[:, 1, 0], Jx[:, 1, 1]
        det = a * d - b * c
        dx = (d * r[:, 0] - b * r[:, 1]) / det
        dy = (-c * r[:, 0] + a * r[:, 1]) / det
        P[:, 0] -= dx
        P[:, 1] -= dy
        if np.max(np.abs(r)) < 1e-10:
            break
    return P


# ---------------------------------------------------------------------- results
@dataclass
class PoseUncertainty:
    """A pose ``a_T_b`` with the covariance of ``[dtheta, dt]`` in frame ``a``."""

    frame_a: str
    frame_b: str
    T: np.ndarray
    cov: np.ndarray  # (6, 6): rad, length unit; parent (a) frame
    gauge_invariant: bool = True
    gauge_directions: list = field(default_factory=list)  # unit 6-vectors [rot rad, t / L]

    @property
    def sigma_rotation_deg(self) -> np.ndarray:
        return _deg(np.sqrt(np.maximum(np.diag(self.cov)[:3], 0.0)))

    @property
    def sigma_translation(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov)[3:], 0.0))

    @property
    def sigma_distance(self) -> float:
        """Sigma of ``|a_t_b|`` (e.g. a stereo baseline)."""
        t = self.T[:3, 3]
        n = np.linalg.norm(t)
        if n == 0:
            return 0.0
        u = t / n
        return float(np.sqrt(max(u @ self.cov[3:, 3:] @ u, 0.0)))

    def to_dict(self) -> dict:
        out = {
            "pose": {"R": self.T[:3, :3].tolist(), "t": self.T[:3, 3].tolist()},
            "sigma_rotation_deg": self.sigma_rotation_deg.tolist(),
            "sigma_translation": self.sigma_translation.tolist(),
            "distance": float(np.linalg.norm(self.T[:3, 3])),
            "sigma_distance": self.sigma_distance,
            "covariance": self.cov.tolist(),
            "gauge_invariant": bool(self.gauge_invariant),
        }
        if not self.gauge_invariant:
            out["gauge_directions"] = [np.round(g, 6).tolist() for g in self.gauge_directions]
        return out


@dataclass
class ProjectionUncertainty:
    """Projection uncertainty of one camera over a pixel grid."""

    camera: str
    distance: float  # range [length unit]; inf: at infinity
    u: np.ndarray  # (ny, nx) pixel columns of the grid
    v: np.ndarray  # (ny, nx)
    cov: np.ndarray  # (ny, nx, 2, 2) px^2
    anchors: int  # observations the point is held fixed in

    @property
    def sigma(self) -> np.ndarray:
        """Worst-direction 1-sigma [px]: sqrt of the largest eigenvalue (ny, nx)."""
        return np.sqrt(np.maximum(np.linalg.eigvalsh(self.cov)[..., -1], 0.0))

    def summary(self) -> dict:
        s = self.sigma
        ny, nx = s.shape
        return {
            "distance": "infinity" if np.isinf(self.distance) else float(self.distance),
            "grid": [int(nx), int(ny)],
            "sigma_px_center": float(s[ny // 2, nx // 2]),
            "sigma_px_median": float(np.median(s)),
            "sigma_px_max": float(np.max(s)),
        }


# ---------------------------------------------------------------------- core
class Uncertainty:
    """Covariances of a :class:`CalibrationResult` (see the module docstring).

    Parameters
    ----------
    result : CalibrationResult
    sigma : float, optional
        Corner noise [px] per coordinate. ``None``: estimated from the residuals.
    """

    def __init__(self, result, sigma: float | None = None):
        import gtsam

        if sigma is not None and not (np.isfinite(sigma) and sigma > 0):
            raise InputError(f"sigma must be a positive number of pixels, got {sigma!r}")
        self.result = result
        self.problem = p = result.problem
        self.values = result.values
        self.L = _scene_size(result)
        self._index()
        self._information()
        n_enc = self.n_encoder_rows
        self.n_points = p.obs.n_points
        self.n_eff = p.n_free_parameters() - result.gauge.dof
        self.dof = 2 * self.n_points + n_enc - self.n_eff
        self.ssr = float(self.e @ self.e)
        self.sigma_estimated = float(np.sqrt(self.ssr / self.dof)) if self.dof > 0 else float("nan")
        self.sigma_given = sigma is not None
        self.sigma = float(sigma) if sigma is not None else self.sigma_estimated
        self.error: str | None = None
        self.engine = "gtsam.Marginals"
        self.engine_note: str | None = None
        self.marginals = None
        self._scale = 1.0
        self._fact = None
        self._schur: SchurCovariance | None = None
        if not np.isfinite(self.sigma):
            self.error = (f"no degrees of freedom left to estimate the noise (2N = "
                          f"{2 * self.n_points}, free parameters {self.n_eff}); give sigma")
            return
        try:
            # linearised here, not inside Marginals: a Python-held Values reaches the
            # Python factors by reference (solve.lm's docstring says why that matters)
            vals = result.gtsam_values
            if n_enc == 0:
                self.marginals = gtsam.Marginals(result.graph.linearize(vals), vals)
                self._scale = self.sigma**2
            else:
                self.marginals = gtsam.Marginals(self._graph_with_sigma().linearize(vals), vals)
        except Exception as exc:  # noqa: BLE001 - reported, never raised
            self._fallback(exc)
        self._gauge_basis()

    # -------------------------------------------------------------- bookkeeping
    def _index(self):
        p = self.problem
        self.var_of = {v.key: v for v in p.variables}
        self.mask = {v.key: _free_mask(p, v) for v in p.variables}
        self.col0 = {}
        n = 0
        for v in p.variables:
            self.col0[v.key] = n
            n += int(self.mask[v.key].sum())
        self.n_cols = n

    def _cols(self, key) -> np.ndarray:
        """Free-column indices of a variable's tangent rows (-1 for fixed entries)."""
        cache = self.__dict__.setdefault("_cols_cache", {})
        if key not in cache:
            m = self.mask[key]
            out = -np.ones(len(m), dtype=int)
            out[m] = self.col0[key] + np.arange(int(m.sum()))
            cache[key] = out
        return cache[key]

    def _reprojection_blocks(self):
        """Per observation (``problem.specs()`` order): its residuals ``e`` (m,), the free
        columns ``idx`` its Jacobian touches and that Jacobian's dense block (m, len(idx))."""
        for spec in self.problem.specs():
            vv = {k: self.values[k] for k in spec.keys}
            e, jac = reprojection_residual(spec, vv, want_jac=True)
            idx, blocks = [], []
            for k, J in jac.items():
                c = self._cols(k)
                keep = c >= 0
                idx.append(c[keep])
                blocks.append(J[:, keep])
            yield e, np.concatenate(idx), np.hstack(blocks)

    def _prior_rows(self):
        """The prior rows below the reprojection rows (whitened), as ``(rows, cols, vals)``
        counted from 0: encoder values, then robot poses (a noisy measured pose's Pose3
        prior)."""
        import gtsam

        p = self.problem
        rows, cols, vals = [], [], []
        r0 = 0
        # encoder priors: measured joint values with sigma are variables with a prior
        for v in p.variables:
            if v.role != "value":
                continue
            j = p.setup.frame(v.name).joint
            if j.value == "measured" and j.sigma is not None:
                rows.append(np.array([r0]))
                cols.append(np.array([self.col0[v.key]]))
                vals.append(np.array([1.0 / j.sigma]))
                r0 += 1
        # robot noise: a noisy measured pose's Pose3 prior rows, like the encoder rows (whitened)
        for v in p.variables:
            if v.role != "measured":
                continue
            M = p.obs.configurations[v.config_index].measured[v.name]
            _, H = pose_pin_residual(np.asarray(M, float), np.arange(6), self.values[v.key], gtsam)
            Hw = H / np.asarray(pose_prior_sigmas(p, v))[:, None]
            ri, ci = np.nonzero(Hw)
            rows.append(ri + r0)
            cols.append(self._cols(v.key)[ci])
            vals.append(Hw[ri, ci])
            r0 += 6
        return rows, cols, vals, r0

    def _information(self):
        """The stacked residuals, the data information of the reprojection rows ``H_r = Jrᵀ
        Jr`` (sparse, free columns, summed from each observation's dense block: no Jacobian
        of all rows is held) and the prior rows ``J_e`` (whitened, sparse)."""
        import scipy.sparse as sp

        rows, cols, vals, es = [], [], [], []
        self.obs_residuals = []
        for e, idx, Jb in self._reprojection_blocks():
            es.append(e)
            self.obs_residuals.append(e)
            m = len(idx)
            rows.append(np.repeat(idx, m))
            cols.append(np.tile(idx, m))
            vals.append((Jb.T @ Jb).ravel())
        self.e = np.concatenate(es) if es else np.zeros(0)
        self.n_res = len(self.e)
        cat = (lambda a: np.concatenate(a)) if rows else (lambda a: np.zeros(0))
        # duplicates (several observations on one pair of columns) are summed
        self.H_r = sp.csc_matrix((cat(vals), (cat(rows).astype(int), cat(cols).astype(int))),
                                 shape=(self.n_cols, self.n_cols))
        pr, pc, pv, n_prior = self._prior_rows()
        catp = (lambda a: np.concatenate(a)) if pr else (lambda a: np.zeros(0))
        self.J_e = sp.csc_matrix((catp(pv), (catp(pr).astype(int), catp(pc).astype(int))),
                                 shape=(n_prior, self.n_cols))
        self.n_encoder_rows = n_prior

    @property
    def J(self):
        """The whole sparse data Jacobian (free columns): the reprojection rows
        (``problem.specs()`` order), then the prior rows ``J_e``. Built on demand (the
        noise-level fit, ``analysis.vce``, reads its rows); the covariances use ``H_r``."""
        import scipy.sparse as sp

        if "_J" not in self.__dict__:
            rows, cols, vals = [], [], []
            r0 = 0
            for e, idx, Jb in self._reprojection_blocks():
                ri, ci = np.nonzero(Jb)
                rows.append(ri + r0)
                cols.append(idx[ci])
                vals.append(Jb[ri, ci])
                r0 += len(e)
            cat = (lambda a: np.concatenate(a)) if rows else (lambda a: np.zeros(0))
            Jr = sp.csc_matrix((cat(vals), (cat(rows).astype(int), cat(cols).astype(int))),
                               shape=(r0, self.n_cols))
            self.__dict__["_J"] = sp.vstack([Jr, self.J_e]).tocsc()
        return self.__dict__["_J"]

    def _graph_with_sigma(self):
        """The solve's graph with reprojection noise ``self.sigma`` (used with encoder priors,
        whose own sigmas set their weight against the corners): the same builder as the
        solve's, with the noise as an argument."""
        graph, _ = build_graph(self.problem, self.values, self.result.gauge, self.values,
                               pixel_sigma=self.sigma)
        return graph

    def _gauge_basis(self):
        """Gauge null space of the data Hessian in free tangent columns: (n_cols, k)."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spl

        pins = self.result.gauge.pins
        k = sum(len(pn["rows"]) for pn in pins)
        self.N = np.zeros((self.n_cols, 0))
        if k == 0:
            return
        a = []
        for pn in pins:
            c = self._cols(pn["key"])
            a += [int(c[r]) for r in pn["rows"]]
        a = np.array(a)
        b = np.setdiff1d(np.arange(self.n_cols), a)
        # scaled coordinates y = w x so that rotations and lengths compare
        w = np.ones(self.n_cols)
        for v in self.problem.variables:
            c = self._cols(v.key)
            if v.kind == "pose":
                w[c[3:]] = 1.0 / self.L
            elif v.role == "value" and self.problem.setup.frame(v.name).joint.type == "prismatic":
                w[c] = 1.0 / self.L
        Wi = sp.diags(1.0 / w)
        H = (Wi @ (self.H_r + self.J_e.T @ self.J_e) @ Wi).tocsc()  # (J W^-1)^T (J W^-1)
        Hbb = H[b][:, b].tocsc()
        Hba = H[b][:, a].toarray()
        try:
            Nb = -spl.splu(Hbb).solve(Hba)
        except Exception as exc:  # noqa: BLE001 - reported, never raised
            self.error = self.error or f"gauge basis: {type(exc).__name__}: {exc}"
            return
        Ny = np.zeros((self.n_cols, k))
        Ny[a] = np.eye(k)
        Ny[b] = Nb
        Ny /= np.linalg.norm(Ny, axis=0)
        self.N = Ny / w[:, None]  # tangent units, unit norm in scaled units

    # -------------------------------------------------------------- covariances
    def cov(self, keys: list[int]) -> np.ndarray:
        """Joint covariance of the tangents of ``keys`` (full tangent rows, in order).

        Units: rad / length for poses, px etc. for intrinsics; fixed intrinsics entries
        have zero rows and columns.
        """

        keys = list(dict.fromkeys(keys))
        memo = self.__dict__.setdefault("_cov_memo", {})
        if tuple(keys) in memo:
            return memo[tuple(keys)].copy()
        dims = [self.var_of[k].dim for k in keys]
        off = np.concatenate([[0], np.cumsum(dims)])
        C = None
        if self.marginals is not None:
            try:
                C = self._cov_marginals(keys, off)
            except Exception as exc:  # noqa: BLE001 - GTSAM's Cholesky refused: fall back
                self._fallback(exc)
        if C is None:
            C = self._cov_numpy(keys, off)
        m = np.concatenate([self.mask[k] for k in keys])
        C[~m, :] = 0.0
        C[:, ~m] = 0.0
        if len(memo) < 64:
            memo[tuple(keys)] = C.copy()
        return C

    def _cov_marginals(self, keys, off):
        import gtsam

        C = np.zeros((off[-1], off[-1]))
        if len(keys) == 1:
            C[:] = self.marginals.marginalCovariance(keys[0])
        else:
            kv = gtsam.KeyVector()
            for k in keys:
                kv.append(k)
            jm = self.marginals.jointMarginalCovariance(kv)
            for i, ki in enumerate(keys):
                for j in range(i, len(keys)):
                    blk = jm.at(ki, keys[j])
                    C[off[i]:off[i + 1], off[j]:off[j + 1]] = blk
                    C[off[j]:off[j + 1], off[i]:off[i + 1]] = blk.T
        return C * self._scale

    def _fallback(self, exc):
        """Switch to the scaled sparse factorization (GTSAM's Cholesky refused)."""
        self.marginals = None
        self.engine = "numpy (Jacobi-scaled factorization of the Gauss-Newton Hessian)"
        self.engine_note = (f"gtsam.Marginals failed ({type(exc).__name__}: "
                            f"{str(exc).strip().splitlines()[0]}); same Hessian, factorized "
                            "after scaling its diagonal to 1")

    def _hessian(self):
        """The Gauss-Newton information of the free columns, as the solve's graph with the
        pixel sigma has it: ``((Jrᵀ Jr + pins) / sigma² + Jeᵀ Je)`` (sparse), the pins
        scaled alike (as in Marginals), ``Je`` the encoder-prior rows."""
        import scipy.sparse as sp

        prec = np.zeros(self.n_cols)
        for pn in self.result.gauge.pins:
            c = self._cols(pn["key"])
            for r, sg in zip(pn["rows"], pn["sigma"], strict=True):
                prec[c[r]] += 1.0 / sg**2
        return ((self.H_r + sp.diags(prec)) / self.sigma**2 + (self.J_e.T @ self.J_e)).tocsc()

    def schur(self) -> SchurCovariance:
        """The covariance by a Schur complement over the per-configuration blocks
        (``analysis.schur``): linear in the number of configurations."""
        if self._schur is None:
            groups: dict[int, list[np.ndarray]] = {}
            for v in self.problem.variables:
                if v.config is not None:
                    c = self._cols(v.key)
                    groups.setdefault(v.config, []).append(c[c >= 0])
            local = [np.concatenate(g) for _, g in sorted(groups.items())]
            self._schur = SchurCovariance(self._hessian(), local)
        return self._schur

    def _factor(self):
        import scipy.sparse as sp
        import scipy.sparse.linalg as spl

        if self._fact is None:
            H = self._hessian()
            d = np.sqrt(np.maximum(H.diagonal(), 1e-300))
            Dm = sp.diags(1.0 / d)
            Hs = (Dm @ H @ Dm).tocsc()
            if self.n_cols <= 3000:  # small: one dense inverse, then indexing
                import scipy.linalg as sla

                Ci = sla.cho_solve(sla.cho_factor(Hs.toarray()), np.eye(self.n_cols))
                self._fact = (None, d, Ci / np.outer(d, d))
            else:
                self._fact = (spl.splu(Hs), d, None)
        return self._fact

    def _cov_numpy(self, keys, off):
        lu, d, full = self._factor()
        cols = np.concatenate([self._cols(k) for k in keys])
        ok = cols >= 0
        c = cols[ok]
        if full is not None:
            X = full[np.ix_(c, c)]
        else:
            E = np.zeros((self.n_cols, len(c)))
            E[c, np.arange(len(c))] = 1.0 / d[c]
            X = lu.solve(E)[c] / d[c][:, None]
        C = np.zeros((off[-1], off[-1]))
        C[np.ix_(ok, ok)] = 0.5 * (X + X.T)
        return C

    def _gauge_rows(self, keys: list[int]) -> np.ndarray:
        """Rows of the gauge basis for the full tangents of ``keys`` (fixed entries 0)."""
        blocks = []
        for k in dict.fromkeys(keys):
            c = self._cols(k)
            B = np.zeros((len(c), self.N.shape[1]))
            B[c >= 0] = self.N[c[c >= 0]]
            blocks.append(B)
        return np.vstack(blocks) if blocks else np.zeros((0, self.N.shape[1]))

    def _pose_from_chain(self, terms: list[Term], frame_a: str, frame_b: str) -> PoseUncertainty:
        T, jac = evaluate_chain(terms, {k: self.values[k] for k in chain_keys(terms)}, want_jac=True)
        keys = list(jac)
        if not keys:
            return PoseUncertainty(frame_a, frame_b, T, np.zeros((6, 6)))
        Jtau = np.hstack([np.atleast_2d(jac[k]).reshape(6, -1) for k in keys])
        B = _block_R(T[:3, :3])
        Jout = B @ Jtau
        C = Jout @ self.cov(keys) @ Jout.T
        pu = PoseUncertainty(frame_a, frame_b, T, 0.5 * (C + C.T))
        self._flag_gauge(pu, Jout, keys)
        return pu

    def _flag_gauge(self, pu, Jout, keys):
        if self.N.shape[1] == 0:
            return
        G = Jout @ self._gauge_rows(keys)
        if G.shape[0] == 6:
            G = G * np.array([1, 1, 1, 1 / self.L, 1 / self.L, 1 / self.L])[:, None]
        u, s, _ = np.linalg.svd(G, full_matrices=False)
        r = int(np.sum(s > 1e-6))
        if r:
            pu.gauge_invariant = False
            pu.gauge_directions = [u[:, i] * np.sign(u[np.argmax(np.abs(u[:, i])), i])
                                   for i in range(r)]

    # -------------------------------------------------------------- quantities
    def intrinsics_sigma(self, camera: str) -> dict[str, float]:
        cam = self.problem.setup.camera(camera)
        v = self.problem.var("intrinsics", cam.group)
        sd = np.sqrt(np.maximum(np.diag(self.cov([v.key])), 0.0))
        return {n: float(x) for n, x in zip(cam.param_names, sd, strict=True)}

    def intrinsics_cov(self, camera: str) -> np.ndarray:
        cam = self.problem.setup.camera(camera)
        return self.cov([self.problem.var("intrinsics", cam.group).key])

    def variable_pose(self, v) -> PoseUncertainty:
        """``parent_T_child`` of a rigid or casual variable."""
        f = self.problem.setup.frame(v.name)
        term = Term("pose", key=v.key)
        return self._pose_from_chain([term], f.parent, f.name)

    def scalar_sigma(self, v) -> tuple[float, bool]:
        """Sigma of a joint value (deg / length) or gain, and whether it is gauge-invariant."""
        sd = float(np.sqrt(max(self.cov([v.key])[0, 0], 0.0)))
        j = self.problem.setup.frame(v.name).joint
        if v.role == "value" and j.type == "revolute":
            sd = float(np.degrees(sd))
        inv = True
        if self.N.shape[1]:
            inv = bool(np.max(np.abs(self._gauge_rows([v.key]))) < 1e-6)
        return sd, inv

    def relative_pose(self, frame_a: str, frame_b: str, config: int = 0) -> PoseUncertainty:
        """``frame_a_T_frame_b`` in configuration index ``config``, with its covariance
        propagated through the chain of the tree (joint marginals of every edge on it)."""
        return self._pose_from_chain(self.relative_chain(frame_a, frame_b, config),
                                     frame_a, frame_b)

    def relative_chain(self, frame_a: str, frame_b: str, config: int = 0) -> list[Term]:
        """The chain terms of ``frame_a_T_frame_b`` (evaluate with ``evaluate_chain``)."""
        p = self.problem
        s = p.setup
        names = set(s.frame_names) | {WORLD}
        for f in (frame_a, frame_b):
            if f not in names:
                raise InputError(f"relative_pose: no frame {f!r}")
        if not 0 <= config < len(p.obs.configurations):
            raise InputError(f"relative_pose: no configuration index {config}")
        a = [] if frame_a == WORLD else s.path_from_world(frame_a)
        b = [] if frame_b == WORLD else s.path_from_world(frame_b)
        n = 0
        while n < min(len(a), len(b)) and a[n] == b[n]:
            n += 1
        for f in a[n:] + b[n:]:
            j = s.frame(f).joint
            estimated = j.type in ("rigid", "casual") or j.noisy_pose or (j.is_scalar_joint and (
                j.value == "unknown" or j.scale == "unknown" or j.sigma is not None))
            if not estimated:
                continue
            ok = f in p.used_configs and (j.type == "rigid" or config in p.used_configs[f])
            if j.is_scalar_joint and j.value != "unknown" and j.sigma is None:
                ok = f in p.used_configs  # only the gain is estimated
            if not ok:
                raise InputError(f"relative_pose: frame {f!r} is not estimated in "
                                 f"configuration {config} (no observation passes it)")
        try:
            terms = [p.edge_term(f, config, True) for f in reversed(a[n:])]
            terms += [p.edge_term(f, config, False) for f in b[n:]]
        except (KeyError, AttributeError) as exc:
            raise InputError(f"relative_pose: {frame_a!r} to {frame_b!r} in configuration "
                             f"{config}: an edge on the chain is not known there ({exc})") from None
        return simplify(terms)

    def rigid_pairs(self) -> list[tuple[str, str]]:
        """Camera pairs (by frame order) linked by rigid or fixed edges only."""
        s = self.problem.setup
        cams = [c for c in s.cameras if c.frame in self.problem.used_configs
                or any(r.camera == c.name for r in self.problem.refs)]
        out = []
        for i, ca in enumerate(cams):
            for cb in cams[i + 1:]:
                if ca.frame != cb.frame and self._rigid_path(ca.frame, cb.frame):
                    out.append((ca.name, cb.name))
        return out

    def _rigid_path(self, fa: str, fb: str) -> bool:
        s = self.problem.setup
        a = s.path_from_world(fa)
        b = s.path_from_world(fb)
        n = 0
        while n < min(len(a), len(b)) and a[n] == b[n]:
            n += 1
        return all(s.frame(f).joint.type in ("rigid", "fixed") for f in a[n:] + b[n:])

    def joint_frames(self) -> list[tuple[str, str]]:
        """(joint frame, camera) pairs: the nearest revolute/prismatic frame above a camera
        reached through rigid or fixed edges only."""
        s = self.problem.setup
        out = []
        for c in s.cameras:
            cur = c.frame
            while cur != WORLD and s.frame(cur).joint.type in ("rigid", "fixed"):
                cur = s.frame(cur).parent
            if cur != WORLD and s.frame(cur).joint.is_scalar_joint and cur in self.problem.used_configs:
                out.append((cur, c.name))
        return out

    # -------------------------------------------------------------- projection
    def _anchors(self, camera: str):
        p = self.problem
        out = []
        for ref in p.refs:
            if ref.camera == camera:
                out.append(p.chain(ref))
        return out

    def typical_distance(self, camera: str) -> float:
        p = self.problem
        d = []
        for ref in p.refs:
            if ref.camera != camera:
                continue
            ob = p.obs.configurations[ref.config].observations[ref.index]
            T = camera_T_target(self.result, ref.config, ref.camera, ref.target)
            d.append(np.linalg.norm(T[:3, :3] @ ob.target_points.mean(axis=0) + T[:3, 3]))
        return float(np.median(d)) if d else self.L

    def grid(self, camera: str, nx: int = 16, ny: int | None = None):
        W, H = self.problem.setup.camera(camera).image_size
        ny = ny or max(2, int(round(nx * H / W)))
        u = np.linspace(-0.5, W - 0.5, nx + 1)
        v = np.linspace(-0.5, H - 0.5, ny + 1)
        u = 0.5 * (u[1:] + u[:-1])
        v = 0.5 * (v[1:] + v[:-1])
        return np.meshgrid(u, v)

    def projection_setup(self, camera: str, uv: np.ndarray, distance: float, values=None):
        """Fixed points of the definition: ``(terms per anchor, p_a per anchor, at_inf)``.

        ``values`` (default: the optimum) are the parameters used to unproject and to
        place the points in the anchors' frames.
        """
        vals = self.values if values is None else values
        p = self.problem
        cam = p.setup.camera(camera)
        model = get_model(cam.model)
        K = np.asarray(vals[p.var("intrinsics", cam.group).key], float)
        ray = unproject(model, K, uv)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        inf = not np.isfinite(distance)
        pc = ray if inf else ray * distance
        chains = self._anchors(camera)
        fixed = []
        for terms in chains:
            T, _ = evaluate_chain(terms, vals, want_jac=False)
            fixed.append(pc @ T[:3, :3] if inf else (pc - T[:3, 3]) @ T[:3, :3])
        return chains, fixed, inf

    def reproject(self, camera: str, chains, fixed, inf: bool, values) -> np.ndarray:
        """The definition's projection with parameters ``values`` (no Jacobian)."""
        p = self.problem
        cam = p.setup.camera(camera)
        model = get_model(cam.model)
        K = np.asarray(values[p.key("intrinsics", cam.group)], float)
        acc: np.ndarray | float = 0.0
        for terms, pa in zip(chains, fixed, strict=True):
            T, _ = evaluate_chain(terms, values, want_jac=False)
            acc = acc + (pa @ T[:3, :3].T if inf else pa @ T[:3, :3].T + T[:3, 3])
        pc = np.asarray(acc) / len(chains)
        uv, _, _ = model.project(K, pc, want_jac=False)
        return uv

    def projection(self, camera: str, distance: float | None = None, nx: int = 16,
                   ny: int | None = None, uv: np.ndarray | None = None) -> ProjectionUncertainty:
        """Projection uncertainty over a grid (or at pixels ``uv`` (M, 2)).

        ``distance``: range of the point from the camera [length unit]; ``None``: the
        median distance of the boards this camera saw; ``numpy.inf``: at infinity.
        """
        p = self.problem
        cam = p.setup.camera(camera)
        if not any(r.camera == camera for r in p.refs):
            raise InputError(f"projection: camera {camera!r} has no observation")
        if distance is None:
            distance = self.typical_distance(camera)
        if uv is None:
            U, V = self.grid(camera, nx, ny)
        else:
            U, V = uv[:, 0][None, :], uv[:, 1][None, :]
        pts = np.column_stack([U.ravel(), V.ravel()])
        model = get_model(cam.model)
        kK = p.var("intrinsics", cam.group).key
        K = np.asarray(self.values[kK], float)
        chains, fixed, inf = self.projection_setup(camera, pts, distance)
        M = len(pts)
        keys = [kK]
        # d pc / d tau_a, accumulated per key: (M, 3, dim)
        dpc: dict[int, np.ndarray] = {}
        pc_acc = np.zeros((M, 3))
        for terms, pa in zip(chains, fixed, strict=True):
            T, jac = evaluate_chain(terms, {k: self.values[k] for k in chain_keys(terms)},
                                    want_jac=True)
            R = T[:3, :3]
            pc_acc += pa @ R.T + (0.0 if inf else T[:3, 3])
            # d (R Exp(w) (pa) + t + R v) = -R skew(pa) w + R v
            Dt = np.zeros((M, 3, 6))
            Dt[:, :, :3] = -np.einsum("ij,njk->nik", R, skew_stack(pa))
            if not inf:
                Dt[:, :, 3:] = R
            for k, D in jac.items():
                D = np.atleast_2d(D).reshape(6, -1)
                dpc[k] = dpc.get(k, 0.0) + (Dt.reshape(3 * M, 6) @ D).reshape(M, 3, -1)
                if k not in keys:
                    keys.append(k)
        nA = len(chains)
        pc = pc_acc / nA
        _, Jp, Jx = model.project(K, pc, want_jac=True)
        dims = [self.var_of[k].dim for k in keys]
        off = np.concatenate([[0], np.cumsum(dims)])
        Jq = np.zeros((M, 2, off[-1]))
        Jq[:, :, : dims[0]] = Jp * self.mask[kK]
        for i, k in enumerate(keys):
            if k in dpc:
                Jq[:, :, off[i]:off[i + 1]] += np.einsum("nij,njk->nik", Jx, dpc[k] / nA)
        blocks = {k: (self._cols(k), Jq[:, :, off[i]:off[i + 1]]) for i, k in enumerate(keys)}
        cov = self.schur().quadratic(blocks, M, 2)
        shape = U.shape
        return ProjectionUncertainty(camera, float(distance), U, V,
                                     cov.reshape(*shape, 2, 2), nA)

    # -------------------------------------------------------------- output
    def frames_dict(self) -> dict:
        p = self.problem
        cfgs = p.obs.configurations
        out: dict = {}
        for f in p.setup.frames:
            vs = [v for v in p.variables if v.name == f.name and v.role != "intrinsics"]
            if not vs:
                continue
            entry: dict = {"parent": f.parent}
            for v in vs:
                if v.role in ("rigid", "casual", "measured"):
                    pu = self.variable_pose(v)
                    d = {"sigma_rotation_deg": pu.sigma_rotation_deg.tolist(),
                         "sigma_translation": pu.sigma_translation.tolist(),
                         "gauge_invariant": pu.gauge_invariant}
                    if v.role == "rigid":
                        entry.update(d)
                    else:
                        entry.setdefault("poses", {})[cfgs[v.config].id] = d
                elif v.role == "value":
                    sd, inv = self.scalar_sigma(v)
                    unit = "deg" if f.joint.type == "revolute" else "length"
                    entry.setdefault(f"sigma_values_{unit}", {})[cfgs[v.config].id] = sd
                    if not inv:
                        entry.setdefault("gauge_dependent_values", []).append(cfgs[v.config].id)
                elif v.role == "scale":
                    sd, inv = self.scalar_sigma(v)
                    entry["sigma_scale"] = sd
                    entry["scale_gauge_invariant"] = inv
            if "poses" in entry:
                entry["gauge_invariant"] = all(d["gauge_invariant"] for d in entry["poses"].values())
            out[f.name] = entry
        return out

    def gauge_referenced(self, frames: dict | None = None) -> list[str]:
        """Frames whose estimated edge (pose, joint value) the gauge moves."""
        fr = self.frames_dict() if frames is None else frames
        out = []
        for name, e in fr.items():
            if not e.get("gauge_invariant", True) or e.get("gauge_dependent_values") or (
                    e.get("scale_gauge_invariant") is False):
                out.append(name)
        return out

    def to_dict(self, projection_grid: int = 8) -> dict:
        """The ``uncertainty`` block of calibration.json."""
        p = self.problem
        out: dict = {
            "noise_sigma_px": self.sigma,
            "noise_sigma_source": "given" if self.sigma_given else "estimated",
            "noise_sigma_estimated_px": self.sigma_estimated,
            "ssr_px2": self.ssr,
            "degrees_of_freedom": int(self.dof),
            "n_parameters_effective": int(self.n_eff),
            "method": "first order at the optimum, covariances scaled by noise_sigma_px^2; "
                      "poses as [rotation, translation] in the parent frame",
        }
        if self.error:
            out["error"] = self.error
            return out
        cams = {}
        self.intrinsics_sigma(p.setup.cameras[0].name)  # settles the engine first
        for c in p.setup.cameras:
            if not any(r.camera == c.name for r in p.refs):
                continue
            entry: dict[str, dict] = {"sigma": self.intrinsics_sigma(c.name)}
            pr = {}
            for label, dist in (("typical", None), ("infinity", np.inf)):
                pr[label] = self.projection(c.name, dist, nx=projection_grid).summary()
            entry["projection_uncertainty"] = pr
            cams[c.name] = entry
        out["cameras"] = cams
        out["frames"] = frames = self.frames_dict()
        rel: dict = {}
        for a, b in self.rigid_pairs():
            fa, fb = p.setup.camera(a).frame, p.setup.camera(b).frame
            rel.setdefault(a, {})[b] = self.relative_pose(fa, fb).to_dict()
        for jf, c in self.joint_frames():
            ci = p.used_configs[jf][0]
            d = self.relative_pose(jf, p.setup.camera(c).frame, ci).to_dict()
            d["relative_to"] = "joint frame"
            rel.setdefault(jf, {})[c] = d
        out["relative"] = rel
        loss = self.result.solver.get("loss", "none")
        if loss not in (None, "none"):
            out["note"] = (f"robust loss {loss}: covariances from GTSAM's reweighted Hessian at "
                           "the optimum, noise from the raw residuals (approximate)")
        out["engine"] = self.engine
        if self.engine_note:
            out["engine_note"] = self.engine_note
        out["gauge"] = {
            "dof": int(self.result.gauge.dof),
            "pinned": [pn["text"] for pn in self.result.gauge.pins],
            "gauge_referenced_frames": self.gauge_referenced(frames),
            "note": "intrinsics and poses between cameras and targets are gauge-invariant; "
                    "the values and sigmas of gauge-referenced frames hold in the pinned "
                    "convention only (their pinned coordinates have sigma ~0 by construction)",
        }
        return out


def uncertainty_of(result: CalibrationResult, sigma: float | None = None) -> Uncertainty:
    """The :class:`Uncertainty` of a calibration result (``sigma`` [px] per coordinate, or
    estimated from the residuals when None), computed once per sigma and kept with it."""
    if sigma is None and "noise" in result.cache:  # the levels of analysis.vce's fit
        sigma = result.cache["noise"].sigma_px
    cache = result.cache.setdefault("uncertainty", {})
    if sigma not in cache:
        cache[sigma] = Uncertainty(result, sigma)
    return cache[sigma]


def uncertainty_block(result: CalibrationResult, sigma: float | None = None) -> dict:
    """The ``uncertainty`` block of calibration.json; an ``error`` entry, never a raise (the
    calibration itself is still valid), except for a bad ``sigma`` (``InputError``)."""
    try:
        return uncertainty_of(result, sigma).to_dict()
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - the calibration itself is still valid
        return {"error": f"uncertainty not computed: {type(exc).__name__}: {exc}"}


def calibration_dict(result: CalibrationResult, sigma: float | None = None) -> dict:
    """The content of calibration.json: the result's own dict and its uncertainty block
    (``sigma`` [px]: the given corner noise, else estimated)."""
    out = {**CalibrationResult.to_dict(result), "uncertainty": uncertainty_block(result, sigma)}
    if "noise" in result.cache:  # noise levels of analysis.vce: the `noise` block
        out["noise"] = result.cache["noise"].to_dict()
    return out


class Calibration(CalibrationResult):
    """What ``slrigid.calibrate`` returns: the solve's :class:`CalibrationResult` with its
    analysis, ``uncertainty()`` and a ``to_dict()`` that is calibration.json (uncertainty
    block included)."""

    @classmethod
    def of(cls, result: CalibrationResult) -> Calibration:
        return cls(**{f.name: getattr(result, f.name) for f in dataclasses.fields(result)})

    def uncertainty(self, sigma: float | None = None) -> Uncertainty:
        """Covariances at the optimum (``sigma`` [px], estimated when None); kept per sigma."""
        return uncertainty_of(self, sigma)

    def to_dict(self, sigma: float | None = None) -> dict:
        """calibration.json; ``sigma`` [px]: the given corner noise for the uncertainty block."""
        return calibration_dict(self, sigma)


__all__ = ["Calibration", "Uncertainty", "PoseUncertainty", "ProjectionUncertainty", "calibration_dict",
           "uncertainty_block", "uncertainty_of", "unproject"]
