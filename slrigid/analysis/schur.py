"""analysis layer: covariances from the Gauss-Newton Hessian by a Schur complement over the
per-configuration blocks, in time and memory linear in the number of configurations.

The free tangent columns split into the *global* ones (intrinsics, rigid frames, joint
gains: a few dozen) and one *local* block per configuration (its casual poses and unknown
joint values). No factor links two configurations, so with the columns ordered
``[g, l_1, ..., l_n]`` the Hessian is an arrow::

    H = [[A,    B_1, ..., B_n],
         [B_1ᵀ, D_1,          ],
         [...,       ...,     ],
         [B_nᵀ,           D_n]]

and, with ``S = A - Σ B_i D_i⁻¹ B_iᵀ`` (the global block's information once the local blocks
are marginalised) and ``W_i = D_i⁻¹ B_iᵀ``, the covariance ``C = H⁻¹`` is::

    C_gg = S⁻¹,   C_gi = -S⁻¹ W_iᵀ,   C_ij = δ_ij D_i⁻¹ + W_i S⁻¹ W_jᵀ.

A Jacobian ``J = [J_g, J_1, ..., J_n]`` of some output then has the covariance
``J C Jᵀ = G S⁻¹ Gᵀ + Σ_i J_i D_i⁻¹ J_iᵀ`` with ``G = J_g - Σ_i J_i W_i``: no dense matrix
over all poses is ever formed. Each inverse is a Cholesky factorization after scaling the
diagonal to 1 (the gauge pins make the diagonal span many decades).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def scaled_inverse(M: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix by Cholesky after Jacobi scaling
    (``D^-1/2 M D^-1/2`` has unit diagonal); symmetric to round-off."""
    import scipy.linalg as sla

    d = np.sqrt(np.maximum(np.diag(M), 1e-300))
    Ms = M / np.outer(d, d)
    Ci = sla.cho_solve(sla.cho_factor(Ms), np.eye(len(M)))
    Ci = Ci / np.outer(d, d)
    return 0.5 * (Ci + Ci.T)


@dataclass
class LocalBlock:
    """One configuration's block: its columns, ``D⁻¹`` and ``W = D⁻¹ Bᵀ``."""

    cols: np.ndarray  # free-column indices (into the Hessian)
    D_inv: np.ndarray  # (m, m)
    W: np.ndarray  # (m, n_global)


class SchurCovariance:
    """Covariances of a sparse Hessian ``H`` (free columns) whose columns ``local_groups``
    (one index array per configuration) couple only to themselves and to the rest.

    ``cov(cols)`` gives the joint covariance of any set of columns; ``quadratic(blocks)``
    the covariance ``J C Jᵀ`` of a Jacobian given by column blocks, per output row group.
    """

    def __init__(self, H, local_groups: list[np.ndarray]):
        n = H.shape[0]
        groups = [np.asarray(g, dtype=int) for g in local_groups if len(g)]
        is_local = np.zeros(n, dtype=bool)
        for g in groups:
            if is_local[g].any():
                raise ValueError("SchurCovariance: a column is in two local groups")
            is_local[g] = True
        self.global_cols = np.flatnonzero(~is_local)
        self.n = n
        H = H.tocsr()
        g = self.global_cols
        A = H[g][:, g].toarray()
        # where each column sits: -1 global, else its group and position in it
        self.group_of = -np.ones(n, dtype=int)
        self.pos_in = np.zeros(n, dtype=int)
        self.gpos = -np.ones(n, dtype=int)
        self.gpos[g] = np.arange(len(g))
        self.blocks: list[LocalBlock] = []
        S = A.copy()
        Hg = H[g].tocsc()  # global rows: B_i is a column slice of it
        for i, cols in enumerate(groups):
            D = H[cols][:, cols].toarray()
            B = Hg[:, cols].toarray()  # (n_global, m)
            D_inv = scaled_inverse(D)
            W = D_inv @ B.T
            S -= B @ W
            self.blocks.append(LocalBlock(cols, D_inv, W))
            self.group_of[cols] = i
            self.pos_in[cols] = np.arange(len(cols))
        self.S_inv = scaled_inverse(0.5 * (S + S.T)) if len(g) else np.zeros((0, 0))

    # ------------------------------------------------------------------ covariances
    def _split(self, cols: np.ndarray):
        """Per requested column: its row of ``-W_i`` mapped to global (n_global,), plus the
        local part (group, position)."""
        return self.group_of[cols], self.pos_in[cols]

    def cov(self, cols: np.ndarray) -> np.ndarray:
        """Joint covariance of the free columns ``cols`` (k,) -> (k, k)."""
        cols = np.asarray(cols, dtype=int)
        k = len(cols)
        ng = len(self.global_cols)
        # E: each column as a combination of the global columns, C = E S⁻¹ Eᵀ + local terms
        E = np.zeros((k, ng))
        grp, pos = self._split(cols)
        for r in range(k):
            if grp[r] < 0:
                E[r, self.gpos[cols[r]]] = 1.0
            else:
                E[r] = -self.blocks[grp[r]].W[pos[r]]
        C = E @ self.S_inv @ E.T
        for i in set(grp[grp >= 0].tolist()):
            rows = np.flatnonzero(grp == i)
            C[np.ix_(rows, rows)] += self.blocks[i].D_inv[np.ix_(pos[rows], pos[rows])]
        return 0.5 * (C + C.T)

    def quadratic(self, blocks: dict[int, tuple[np.ndarray, np.ndarray]], n_out: int,
                  out_dim: int) -> np.ndarray:
        """Per-output covariance ``J C Jᵀ``, with ``J`` given as column blocks.

        ``blocks``: variable id -> ``(cols (d,), Jb (n_out, out_dim, d))``: the Jacobian of
        ``n_out`` outputs of ``out_dim`` components each with respect to free columns
        ``cols`` (-1 for entries that are not free: ignored). Returns ``(n_out, out_dim,
        out_dim)``: the covariance of each output; cross-output terms are not formed.
        """
        ng = len(self.global_cols)
        G = np.zeros((n_out, out_dim, ng))
        local: dict[int, np.ndarray] = {}  # group -> J_i (n_out, out_dim, m_i)
        for cols, Jb in blocks.values():
            cols = np.asarray(cols, dtype=int)
            keep = cols >= 0
            cols, Jb = cols[keep], Jb[..., keep]
            grp, pos = self._split(cols)
            glob = grp < 0
            if glob.any():
                G[..., self.gpos[cols[glob]]] += Jb[..., glob]
            for i in set(grp[~glob].tolist()):
                sel = grp == i
                Ji = local.setdefault(i, np.zeros((n_out, out_dim, len(self.blocks[i].cols))))
                Ji[..., pos[sel]] += Jb[..., sel]
        for i, Ji in local.items():
            G -= Ji @ self.blocks[i].W
        out = np.einsum("npg,gh,nqh->npq", G, self.S_inv, G)
        for i, Ji in local.items():
            out += np.einsum("npa,ab,nqb->npq", Ji, self.blocks[i].D_inv, Ji)
        return 0.5 * (out + np.swapaxes(out, 1, 2))


__all__ = ["SchurCovariance", "scaled_inverse"]
