"""The windowed normal equations of a lagged design, from statistics of the run computed once.

A lagged model's design columns are ``Z_j = x_j[0] + v_j`` with ``v_j`` the lag's output for
the column's change ``u_j = x_j - x_j[0]`` (at rest in steady state with the first sample). The
normal equations over the window ``[a, b)`` need, per particle,

- ``sum_W v_j`` and ``sum_W v_j y``: linear in the impulse response ``g``,
  ``sum_m g[m] corr_j[m]`` with ``corr_j[m] = sum_{s in W} y[s] u_j[s - m]``;
- ``sum_W v_i v_j = P_ij(b) - P_ij(a)`` with ``P_ij(e) = sum_{s < e} v_i v_j``. Only the
  inputs before ``e`` reach those samples, so ``P_ij(e)`` is the energy of the response to the
  inputs cut at ``e`` over all time, ``sum_l rho[|l|] r_ij[l]`` (``rho`` the autocorrelation
  of ``g``, ``r_ij`` the cross-correlation of the cut inputs), less the energy of its free
  response after ``e``, ``x_i(e)' Q x_j(e)`` (``x(e)`` the lag's state at ``e``, ``Q`` its
  observability Gramian).

Every particle-dependent sequence there (``g[m]``, ``rho[l]``, the state's weights
``A^m B``) is a combination of the two modal functions of :func:`model.hitch.lag.second_order_modes`
(:class:`model.hitch.lag.FohRealization`). So the run enters only through fixed sequences
(cross-correlations, correlations with the target and with the window, the inputs reversed
from each edge), computed once by FFT, and a swarm needs one product of those sequences with its
two modal functions per particle, over the lag's memory only (a fast lag forgets its input after
a few hundred samples) or over the run for a slow one.

A long memory is summed by blocks of Chebyshev nodes rather than sample by sample (on a short
enough block the modal functions are a polynomial of degree 63 to rounding, see
:data:`_BLOCK_PHASE`). Nothing is approximated beyond rounding: what the memory leaves out is
below ``1e-17`` of the lag's response, what the blocks leave out below ``1e-22``;
``docs/fitting.md`` ("The lagged model's fast normal equations") has the derivation and the
measured agreement with the convolution.
"""

from __future__ import annotations

import functools
import hashlib
import threading
import weakref
from collections.abc import Sequence

import numpy as np
import scipy.fft

from model.hitch.lag import FohRealization, second_order_modes

__all__ = ["LagRunStatistics", "lagged_normal_equations", "shared_run_statistics"]

_MIN_BUCKET = 64
"""Particles whose memories fall within a factor of two (and at least this many samples) share
one product with the run's sequences: each bucket is one matrix product."""

_NODES = 64
"""Chebyshev nodes per block of a quadrature level."""

_BLOCK_PHASE = 22.0
"""Largest ``rate_max (B - 1) dt / 2`` of a block of ``B`` samples summed by its nodes: the
modal functions there are ``e^{p t}`` with ``|p (B - 1) dt / 2| <= 22``, whose Chebyshev
coefficients beyond degree 63 are below ``2 (11^64 / 64!) = 7e-23`` of their largest value."""

_MIN_BLOCK = 4 * _NODES
"""Smallest block summed by its nodes; below it the samples themselves are cheaper."""


@functools.lru_cache(maxsize=32)
def _chebyshev_weights(B: int, d: int) -> np.ndarray:
    """``(d, B)``: per Chebyshev node, the value at each of ``B`` equally spaced samples of
    ``[-1, 1]`` of the degree ``d - 1`` interpolant through ``d`` nodes that is 1 at that node
    and 0 at the others (its Lagrange basis)."""
    theta = np.pi * (np.arange(d) + 0.5) / d
    k = np.arange(d)
    # interpolant coefficients a_k = sum_q W[k, q] f(x_q)
    W = (2.0 / d) * np.cos(np.outer(k, theta))
    W[0] *= 0.5
    x = np.linspace(-1.0, 1.0, B)
    T = np.cos(np.outer(np.arccos(np.clip(x, -1.0, 1.0)), k))
    out = np.ascontiguousarray((T @ W).T)
    out.flags.writeable = False
    return out


def _cross_spectra(U: np.ndarray, nfft: int) -> np.ndarray:
    return scipy.fft.rfft(U, nfft, axis=0)


class LagRunStatistics:
    """One run's statistics for the windowed normal equations of its lagged design columns.

    Parameters
    ----------
    columns
        ``(n, m)`` design columns over the whole run (before the lag).
    target
        ``(n,)`` the target over the whole run.
    span
        The window: the slice of samples the cost sees.

    Attributes
    ----------
    n_columns
        ``m``.
    static_gram, static_moment
        ``X_W' X_W`` and ``X_W' y_W`` of the columns without the lag (for a particle whose lag
        is none).
    """

    def __init__(self, columns: np.ndarray, target: np.ndarray, span: slice) -> None:
        X = np.asarray(columns, dtype=np.float64)
        y = np.asarray(target, dtype=np.float64)
        a, b = int(span.start), int(span.stop)
        self._a, self._b = a, b
        self.n_columns = int(X.shape[1])
        XW, yW = X[a:b], y[a:b]
        self.static_gram = XW.T @ XW
        self.static_moment = XW.T @ yW
        self._x0 = X[0].copy()
        self._n_w = float(b - a)
        self._sum_y = float(yW.sum())
        U = X[:b] - X[0]
        # Columns constant over the run (the offset) are not changed by the lag.
        self._nz = np.flatnonzero(np.any(U != 0.0, axis=0))
        U = np.ascontiguousarray(U[:, self._nz])
        k = self._nz.size
        self._pairs = [(i, j) for i in range(k) for j in range(i, k)]
        self._iu = np.array([i for i, _ in self._pairs], dtype=int)
        self._ju = np.array([j for _, j in self._pairs], dtype=int)
        rows: list[np.ndarray] = []
        self._edge_rows: list[tuple[int, slice, slice, np.ndarray]] = []
        for e in ([b, a] if a > 0 else [b]):
            Ue = U[:e]
            nfft = scipy.fft.next_fast_len(2 * e - 1, real=True)
            F = _cross_spectra(Ue, nfft)
            r0 = np.empty(len(self._pairs))
            start = len(rows)
            for p, (i, j) in enumerate(self._pairs):
                # r_ij[l] + r_ji[l] for l >= 0 in one inverse transform
                both = scipy.fft.irfft(2.0 * (F[:, i].conj() * F[:, j]).real, nfft)[:e]
                r0[p] = 0.5 * both[0]
                rows.append(both[1:])
            pair_rows = slice(start, len(rows))
            start = len(rows)
            rows.extend(Ue[::-1, j] for j in range(k))
            self._edge_rows.append((e, pair_rows, slice(start, len(rows)), r0))
        nfft = scipy.fft.next_fast_len(2 * b - 1, real=True)
        FU = _cross_spectra(U, nfft)
        self._corr0 = {}
        self._corr_rows = {}
        for name, weight in (("one", np.ones(b - a)), ("y", yW)):
            yw = np.zeros(b)
            yw[a:b] = weight
            corr = scipy.fft.irfft(FU.conj() * scipy.fft.rfft(yw, nfft)[:, None], nfft, axis=0)[:b]
            self._corr0[name] = corr[0].copy()
            start = len(rows)
            rows.extend(corr[1:, j] for j in range(k))
            self._corr_rows[name] = slice(start, len(rows))
        self._length = b
        # Sequences as columns, padded to a power of two: every prefix of samples (and of the
        # blocks of a quadrature level) is a contiguous matrix, as fast products need.
        pad = 1 << max(int(b - 1).bit_length(), 1)
        HT = np.zeros((pad, len(rows)))
        for r, seq in enumerate(rows):
            HT[: seq.shape[0], r] = seq
        self._HT = HT
        self._levels: dict[int, np.ndarray] = {}

    @property
    def n_sequences(self) -> int:
        """Sequences a particle is multiplied with (each at most one run long)."""
        return int(self._HT.shape[1])

    def _level(self, B: int, n_blocks: int) -> np.ndarray:
        """Quadrature weights of the first ``n_blocks`` blocks of ``B`` samples:
        ``(n_blocks * d, n_seq)``, so that ``sum_m h[m] f(m dt)`` over those blocks is
        ``sum_nodes f(t_node) weight`` for ``f`` a polynomial of degree below ``d`` on each
        block (the modal functions are, to rounding, on short enough blocks). Computed as far
        as asked and kept."""
        nu = self._levels.get(B)
        done = 0 if nu is None else nu.shape[0] // _NODES
        if done < n_blocks:
            pad, n_seq = self._HT.shape
            upto = min(max(n_blocks, 2 * done), pad // B)
            V = _chebyshev_weights(B, _NODES)
            blocks = self._HT[done * B: upto * B].reshape(upto - done, B, n_seq)
            # block by block: one plain product each (a broadcast batch is far slower)
            more = np.concatenate([V @ blk for blk in blocks], axis=0)
            nu = more if nu is None else np.concatenate([nu, more], axis=0)
            nu = np.ascontiguousarray(nu)
            self._levels[B] = nu
        return nu[: n_blocks * _NODES]

    def _assemble(self, real: FohRealization, Sc: np.ndarray,
                  Ss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The normal equations from the modal sums ``Sc``, ``Ss`` ``(n_seq, P)``."""
        P = real.wn.size
        m, nz, k = self.n_columns, self._nz, self._nz.size
        iu, ju = self._iu, self._ju
        VV = np.zeros((P, k, k))
        for sign, (_, pair_rows, state_rows, r0) in zip((1.0, -1.0), self._edge_rows, strict=False):
            full = (real.rho0[:, None] * r0[None, :] + real.rho_c[:, None] * Sc[pair_rows].T
                    + real.rho_s[:, None] * Ss[pair_rows].T)
            # state at the edge: B sum u c + JB sum u wn s, per column
            x = (real.B[:, None, :] * Sc[state_rows].T[:, :, None]
                 + real.JB[:, None, :] * Ss[state_rows].T[:, :, None])
            tail = (x @ real.Q) @ x.transpose(0, 2, 1)  # x_i' Q x_j (matmul: einsum of three is slower)
            P_e = np.empty((P, k, k))
            P_e[:, iu, ju] = full - tail[:, iu, ju]
            P_e[:, ju, iu] = P_e[:, iu, ju]
            VV += sign * P_e
        lin = {}
        g_c, g_s = real.B[:, 0], real.JB[:, 0]
        for name, rows in self._corr_rows.items():
            lin[name] = (real.D[:, None] * self._corr0[name][None, :]
                         + g_c[:, None] * Sc[rows].T + g_s[:, None] * Ss[rows].T)
        x0 = self._x0
        V1 = np.zeros((P, m))
        V1[:, nz] = lin["one"]
        gram = self._n_w * np.outer(x0, x0)[None] + x0[None, :, None] * V1[:, None, :]
        gram = gram + V1[:, :, None] * x0[None, None, :]
        gram[:, nz[:, None], nz[None, :]] += VV
        moment = np.repeat(x0[None, :] * self._sum_y, P, axis=0)
        moment[:, nz] += lin["y"]
        return gram, moment


_SHARED: weakref.WeakValueDictionary[bytes, LagRunStatistics] = weakref.WeakValueDictionary()
_SHARED_LOCK = threading.Lock()


def shared_run_statistics(columns: np.ndarray, target: np.ndarray,
                          span: slice) -> LagRunStatistics:
    """:class:`LagRunStatistics` of ``columns``, ``target`` and ``span``, the same object for
    the same content while anything holds it.

    A fit builds a simulator of a run several times (its load case, each cross-validation
    fold that trains on it), and the run's statistics (FFTs over the run, the quadrature
    levels filled in as swarms ask) are the same each time. Keyed by a digest of the arrays
    and the window, so equal content is the only way to share; held weakly, so nothing lives
    longer than the simulators that use it.
    """
    X = np.ascontiguousarray(columns, dtype=np.float64)
    y = np.ascontiguousarray(target, dtype=np.float64)
    digest = hashlib.blake2b(digest_size=20)
    for part in (np.array([*X.shape, y.size, int(span.start), int(span.stop)]), X, y):
        digest.update(part.tobytes())
    key = digest.digest()
    with _SHARED_LOCK:
        found = _SHARED.get(key)
    if found is not None:
        return found
    made = LagRunStatistics(X, y, span)
    with _SHARED_LOCK:
        return _SHARED.setdefault(key, made)


def _modes_on_grid(zeta: np.ndarray, c_a: np.ndarray, s_a: np.ndarray, c_b: np.ndarray,
                   s_b: np.ndarray) -> np.ndarray:
    """``[c; wn s]`` ``(2P, len(starts) * len(offsets))`` at the times ``start + offset``
    (start-major), from the modes at the starts (``c_a``, ``s_a``, ``(P, n_starts)``) and at
    the offsets (``c_b``, ``s_b``, ``(P, n_offsets)``) alone: the free response
    over ``t + u`` is that over ``t`` followed by that over ``u``, so with
    ``J^2 = (zeta^2 - 1) I``::

        c(t + u) = c(t) c(u) + (zeta^2 - 1) wn s(t) wn s(u)
        wn s(t + u) = c(t) wn s(u) + wn s(t) c(u)

    (a product of two transcendental evaluations' worth instead of one per time; both terms
    are of one sign or bounded, so nothing cancels).
    """
    q = ((zeta - 1.0) * (zeta + 1.0))[:, None, None]
    P = zeta.size
    out = np.empty((2, P, c_a.shape[1], c_b.shape[1]))
    np.multiply(c_a[:, :, None], c_b[:, None, :], out=out[0])
    out[0] += q * s_a[:, :, None] * s_b[:, None, :]
    np.multiply(c_a[:, :, None], s_b[:, None, :], out=out[1])
    out[1] += s_a[:, :, None] * c_b[:, None, :]
    return out.reshape(2 * P, -1)


def _prefix(F: np.ndarray, n: int) -> np.ndarray:
    out = F[:, :n] if n < F.shape[1] else F
    # a strided operand would take numpy's slow product instead of BLAS
    return out if out.flags.c_contiguous else np.ascontiguousarray(out)


def lagged_normal_equations(stats: Sequence[LagRunStatistics], real: FohRealization,
                            dt_s: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """``Z_W' Z_W`` ``(P, m, m)`` and ``Z_W' y_W`` ``(P, m)`` of the lagged columns of each run.

    Every sequence of every run is summed against the swarm's two modal functions over the
    lag's memory only: a long memory by blocks of Chebyshev nodes (each block as long as the
    lag's fastest mode allows, :data:`_BLOCK_PHASE`), a short one sample by sample. Particles are
    grouped so that each group is one evaluation of the modal functions, shared by the runs, and
    one matrix product per run.

    Parameters
    ----------
    stats
        The runs' statistics, all sampled at ``dt_s``.
    real
        The swarm's lags (:func:`model.hitch.lag.foh_realization`) at ``dt_s``.
    dt_s
        The runs' sample interval (s).
    """
    P = real.wn.size
    longest = max(st._length for st in stats)
    shortest_pad = min(st._HT.shape[0] for st in stats)
    length = np.minimum(real.n_memory, longest).astype(np.int64)
    # Block length: the largest power of two the fastest mode allows.
    limit = 1.0 + 2.0 * _BLOCK_PHASE / np.maximum(real.rate_max * dt_s, 1e-300)
    block = np.exp2(np.floor(np.log2(np.minimum(limit, shortest_pad)))).astype(np.int64)
    n_blocks = -(-length // np.maximum(block, 1))
    by_nodes = (block >= _MIN_BLOCK) & (n_blocks * _NODES < length)
    size_key = np.where(by_nodes, block,
                        -np.ceil(np.log2(np.maximum(length, _MIN_BUCKET))).astype(np.int64))
    sums = [(np.empty((st.n_sequences, P)), np.empty((st.n_sequences, P))) for st in stats]
    nodes = np.cos(np.pi * (np.arange(_NODES) + 0.5) / _NODES)
    plan = []
    for key in np.unique(size_key):
        idx = np.flatnonzero(size_key == key)
        if key < 0:
            n = int(length[idx].max())
            nb = -(-n // _NODES)
            starts = np.arange(nb) * (_NODES * dt_s)
            offsets = np.arange(_NODES) * dt_s
        else:
            nb = int(n_blocks[idx].max())
            n = nb * _NODES
            starts = np.arange(nb) * (int(key) * dt_s)
            offsets = 0.5 * (int(key) - 1) * (1.0 + nodes) * dt_s
        plan.append((int(key), idx, nb, n, np.concatenate([starts, offsets])))
    # One evaluation of the modes for the whole swarm: each particle at its group's times.
    times = np.zeros((P, max(t.size for *_, t in plan)))
    for _, idx, _, _, t in plan:
        times[idx, : t.size] = t
    C, S = second_order_modes(real.wn, real.zeta, times)
    for key, idx, nb, n, t in plan:
        c, s = C[idx], S[idx]
        F = _modes_on_grid(real.zeta[idx], c[:, :nb], s[:, :nb], c[:, nb: t.size],
                           s[:, nb: t.size])[:, :n]
        size = key
        for st, (Sc, Ss) in zip(stats, sums, strict=True):
            if key < 0:
                m = min(n, st._HT.shape[0])
                out = _prefix(F, m) @ st._HT[:m]
            else:
                nb_run = min(nb, st._HT.shape[0] // size)
                out = _prefix(F, nb_run * _NODES) @ st._level(size, nb_run)
            Sc[:, idx] = out[: idx.size].T
            Ss[:, idx] = out[idx.size:].T
    return [st._assemble(real, Sc, Ss) for st, (Sc, Ss) in zip(stats, sums, strict=True)]

