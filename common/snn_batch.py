"""M independent spike-coding networks (eq. 1-3) stepped together in array operations.

`SpikeCodingNetworkBatch` holds M networks with the same `SNN` parameters but their own seeds,
hence their own D, M, theta, weights and state, and steps all of them with one set of numpy
calls: per step a few dozen calls in all instead of a few dozen per network, so the per-network
cost falls roughly as 1/M until the arithmetic dominates (`neurotwin bench`).

Exactness. Row m of the batch follows network m of `common.snn.SpikeCodingNetwork` operation
for operation: the same lazy state (r = s rb, M^T r = s xb, D r = s uhb, V = c V0 + D^T Q), the
same branch decisions per row (reference or not, learned or not, the exact materialisation bound,
greedy spiking one neuron at a time, the spike cap, the renormalisation), the same elementwise
sums in the same order (``D^T x = sum_k D[k] x_k``, ``W psi = (W * psi).sum(-1)``,
``|x|^2 = x_0^2 + x_1^2 + ...``; the fast-weight column of a spike ``D^T D_i`` is formed on the
fly, not stored) and the same operation counts. Hence M separate `SpikeCodingNetwork`s and one
batch of M give the same numbers (`tests/test_snn_batch.py` checks bit-for-bit equality of
u_hat, every state array and every counter, with no tolerance).

Use (an edge host running several agents in one process)::

    batch = SpikeCodingNetworkBatch(scenario.snn, scenario.dt, [snn_seed(scenario, uid) for uid in ids])
    u = np.zeros((len(ids), 3)); got = np.zeros(len(ids), dtype=bool)
    ...                                  # fill the rows of the agents whose reference arrived
    u_hat = batch.step(u, got)           # (M, 3); rows without a reference ignore u
    batch.spikes_last_step[m], batch.fired(m), batch.weight_updates[m], batch.ops_total[m]
    batch.network(m)                     # a SpikeCodingNetwork with row m's state (checkpoints, reports)

Memory per network is D, M, theta and the state, ~ (n_out N + N P + 6 N) floats (~45 kB at
N = 150, P = 30), plus the N x N fast weights G = D^T D (180 kB at N = 150) while the batch's G
fits ``FAST_WEIGHTS_BUDGET`` (``store_fast_weights=False`` forms each spike's column on the fly
instead, with the same bits, ~1.5x slower active steps).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.scenario import SNN
from common.snn import _RENORM_BELOW, LEARN_CLIP, SATURATED, SpikeCodingNetwork, _costs, _draw, _threshold


class SpikeCodingNetworkBatch:
    """M `SpikeCodingNetwork`s with shared parameters, stepped together (see the module docstring)."""

    #: `store_fast_weights="auto"` keeps G = D^T D (M N^2 floats) up to this many bytes
    FAST_WEIGHTS_BUDGET = 64 * 2**20

    def __init__(self, params: SNN, dt: float, seeds: Sequence[int | Sequence[int]], n_out: int = 3,
                 max_spikes_per_step: int | None = None, literal_costs: bool = False,
                 store_fast_weights: bool | str = "auto", n_in: int = 0, u_scale: float = 1.0) -> None:
        if dt <= 0:
            raise ValueError(f"dt: must be > 0 (got {dt})")
        if n_out < 1:
            raise ValueError(f"n_out: must be >= 1 (got {n_out})")
        if len(seeds) < 1:
            raise ValueError("seeds: need at least one network")
        self.params, self.dt, self.n_out = params, float(dt), int(n_out)
        self.predict = params.mode == "predict"
        self.n_in, self.u_scale = (int(n_in), float(u_scale)) if self.predict else (0, 1.0)
        self.m = len(seeds)
        n = self.n = params.neurons
        p = self.p = params.dendrites
        self.literal_costs = literal_costs
        drawn = [_draw(params, n_out, s, self.u_scale) for s in seeds]
        self.D = np.stack([d for d, _, _, _ in drawn])  # (M, n_out, N)
        self.Mden = np.stack([m for _, m, _, _ in drawn])  # (M, N, P): the dendritic matrices M
        self.theta = np.stack([t for _, _, t, _ in drawn])  # (M, P)
        self.A = np.stack([a for _, _, _, a in drawn])  # (M, n_out, P) predict / (M, 0, P) hold
        self.nu_c, self.mu_c = _costs(params, dt, literal_costs)
        if store_fast_weights == "auto":
            store_fast_weights = self.m * n * n * 8 <= self.FAST_WEIGHTS_BUDGET
        self.store_fast_weights = bool(store_fast_weights)
        self.G: np.ndarray | None = None
        self._derive()
        self.a = math.exp(-params.lam * dt)
        self.g = 1.0 - math.exp(-params.k * dt)
        self.learn_rate = params.eta * dt
        thr = _threshold(params, n_out)
        self.err_thr2 = thr ** 2
        self.learn_gain, self.learn_decay = params.learn_gain, params.learn_decay
        self._keep = 1.0 - params.learn_decay
        self._clip = LEARN_CLIP * thr
        self._clip2 = self._clip * self._clip
        self.max_spikes = n if max_spikes_per_step is None else int(max_spikes_per_step)
        mm = self.m
        self.s = np.ones(mm)
        self.rb = np.zeros((mm, n))
        self.xb = np.zeros((mm, p))
        self.uhb = np.zeros((mm, n_out))
        self.c = np.ones(mm)
        self.V0 = np.zeros((mm, n))
        self.Q = np.zeros((mm, n_out))
        self.rho = (self.T / self.d_norm).min(axis=1)
        f = self.f = p + (n_out + self.n_in + 1 if self.predict else 0)
        self.W = np.zeros((mm, n_out, f))
        self.z = np.zeros((mm, f))
        self.learned = np.zeros(mm, dtype=bool)
        self.dendrite_steps = np.zeros(mm, dtype=np.int64)
        self.saturated_steps = np.zeros(mm, dtype=np.int64)
        self.sat_last = np.zeros(mm, dtype=np.int64)
        self.undriven = np.zeros(mm, dtype=np.int64)
        self._count_saturated(slice(None))  # at r = 0
        self.steps = 0
        self.spikes_total = np.zeros(mm, dtype=np.int64)
        self.spikes_last_step = np.zeros(mm, dtype=np.int64)
        self.weight_updates = np.zeros(mm, dtype=np.int64)
        self.ops_total = np.zeros(mm, dtype=np.int64)
        self.ops_last_step = np.zeros(mm, dtype=np.int64)
        self._fired_rows = np.zeros(0, dtype=np.int64)
        self._fired_neurons = np.zeros(0, dtype=np.int64)

    def _derive(self) -> None:
        """T and |D_i| of every row (the same expressions as `SpikeCodingNetwork`)."""
        self.T = np.stack([0.5 * (np.einsum("ij,ij->j", d, d) + self.nu_c + self.mu_c) for d in self.D])
        self.d_norm = np.stack([np.sqrt(np.einsum("ij,ij->j", d, d)) for d in self.D])
        self._T_block = self.T.copy()  # the greedy loop's thresholds: +inf where a neuron already fired
        if self.store_fast_weights:
            D = self.D
            g = D[:, 0, :, None] * D[:, 0, None, :]  # G[m, i] = D_m^T D_m,i (the same sums as the single net)
            for k in range(1, self.n_out):
                g += D[:, k, :, None] * D[:, k, None, :]
            self.G = g

    def _derive_row(self, m: int) -> None:
        d = self.D[m]
        self.T[m] = 0.5 * (np.einsum("ij,ij->j", d, d) + self.nu_c + self.mu_c)
        self.d_norm[m] = np.sqrt(np.einsum("ij,ij->j", d, d))
        self._T_block[m] = self.T[m]
        if self.G is not None:
            g = d[0][:, None] * d[0]
            for k in range(1, self.n_out):
                g += d[k][:, None] * d[k]
            self.G[m] = g

    # ------------------------------------------------------------------ building and views

    @classmethod
    def from_networks(cls, nets: Sequence[SpikeCodingNetwork], **kwargs) -> SpikeCodingNetworkBatch:
        """A batch holding copies of the given networks' weights and state (same params and dt)."""
        if not nets:
            raise ValueError("from_networks: need at least one network")
        first = nets[0]
        for net in nets[1:]:
            if net.params != first.params or net.dt != first.dt or net.n_out != first.n_out or (
                    net.max_spikes != first.max_spikes or (net.nu_c, net.mu_c) != (first.nu_c, first.mu_c)) or (
                    (net.n_in, net.u_scale) != (first.n_in, first.u_scale)):
                raise ValueError("from_networks: the networks must share params, dt, n_out and costs")
        batch = cls(first.params, first.dt, [0] * len(nets), first.n_out, first.max_spikes, n_in=first.n_in,
                    u_scale=first.u_scale, **kwargs)
        batch.nu_c, batch.mu_c = first.nu_c, first.mu_c  # literal or scaled costs, as the networks have
        for m, net in enumerate(nets):
            batch.load_state_dict(m, net.state_dict())
        return batch

    def state_dict(self, m: int) -> dict[str, np.ndarray | int | float]:
        """Row ``m`` as a `SpikeCodingNetwork.state_dict` (load it into a single network to resume)."""
        d: dict[str, np.ndarray | int | float] = {
            "D": self.D[m].copy(), "M": self.Mden[m].copy(), "theta": self.theta[m].copy(), "A": self.A[m].copy(),
            "rb": self.rb[m].copy(), "xb": self.xb[m].copy(), "uhb": self.uhb[m].copy(),
            "V0": self.V0[m].copy(), "Q": self.Q[m].copy(), "W": self.W[m].copy(), "z": self.z[m].copy(),
            "s": float(self.s[m]), "c": float(self.c[m]), "rho": float(self.rho[m]),
            "steps": int(self.steps), "spikes_total": int(self.spikes_total[m]),
            "spikes_last_step": int(self.spikes_last_step[m]), "weight_updates": int(self.weight_updates[m]),
            "ops_total": int(self.ops_total[m]), "ops_last_step": int(self.ops_last_step[m]),
            "learned": int(self.learned[m]), "fired_last_step": self.fired(m),
            "dendrite_steps": int(self.dendrite_steps[m]), "saturated_steps": int(self.saturated_steps[m]),
            "sat_last": int(self.sat_last[m]), "undriven": int(self.undriven[m]),
        }
        return d

    def load_state_dict(self, m: int, d: dict[str, np.ndarray | int | float]) -> None:
        """Set row ``m`` from a `SpikeCodingNetwork.state_dict` (its step counter must match the batch's
        unless the batch has not stepped yet)."""
        for key, arr_name in (("D", "D"), ("M", "Mden"), ("theta", "theta"), ("A", "A"), ("rb", "rb"),
                              ("xb", "xb"), ("uhb", "uhb"), ("V0", "V0"), ("Q", "Q"), ("W", "W"), ("z", "z")):
            if key not in d and key in SpikeCodingNetwork._SINCE:
                continue
            arr = np.array(d[key], dtype=float)
            target = getattr(self, arr_name)
            if arr.shape != target.shape[1:]:
                raise ValueError(f"state_dict[{key!r}]: shape {arr.shape} != {target.shape[1:]}")
            target[m] = arr
        for key in ("s", "c", "rho"):
            getattr(self, key)[m] = float(d[key])  # type: ignore[arg-type]
        for key in ("spikes_total", "spikes_last_step", "weight_updates", "ops_total", "ops_last_step",
                    "dendrite_steps", "saturated_steps", "sat_last", "undriven"):
            getattr(self, key)[m] = int(d.get(key, 0))  # type: ignore[call-overload]
        self.learned[m] = bool(d["learned"])
        self.steps = int(d["steps"])  # type: ignore[call-overload]
        self._derive_row(m)

    def network(self, m: int) -> SpikeCodingNetwork:
        """A standalone `SpikeCodingNetwork` with row ``m``'s weights and state."""
        net = SpikeCodingNetwork(self.params, self.dt, self.n_out, seed=0, max_spikes_per_step=self.max_spikes,
                                 n_in=self.n_in, u_scale=self.u_scale)
        net.nu_c, net.mu_c = self.nu_c, self.mu_c
        net.load_state_dict(self.state_dict(m))
        return net

    @property
    def u_hat(self) -> np.ndarray:
        return self.s[:, None] * self.uhb

    def fired(self, m: int) -> np.ndarray:
        """Neuron indices network ``m`` fired in the last step, in firing order."""
        return self._fired_neurons[self._fired_rows == m]

    @property
    def fired_last_step(self) -> list[np.ndarray]:
        return [self.fired(m) for m in range(self.m)]

    def dense_ann_ops_per_step(self) -> int:
        n, p, o = self.n, self.p, self.n_out
        return n * o + n * n + n * p + n * self.f + o * n + n

    # ------------------------------------------------------------------ dynamics

    def _dtx(self, rows: np.ndarray | slice, x: np.ndarray) -> np.ndarray:
        """D^T x for the given rows: sum_k D[rows, k] x[:, k] in order k = 0, 1, ... ((k, N))."""
        D = self.D
        acc = D[rows, 0, :] * x[:, 0, None]
        for k in range(1, self.n_out):
            acc += D[rows, k, :] * x[:, k, None]
        return acc

    def _sel(self, idx: np.ndarray) -> np.ndarray | slice:
        """``idx`` (sorted row indices) as a slice when it is every row: views instead of copies."""
        return slice(None) if idx.size == self.m else idx

    def _dendrites(self, rows: np.ndarray | slice, s0: np.ndarray) -> np.ndarray:
        """The dendrites' input s0 xb + theta of the given rows (as the single network's `_dendrites`)."""
        arg = self.xb[rows] * s0[rows, None]
        arg += self.theta[rows]
        return arg

    def _count_saturated(self, rows: np.ndarray | slice) -> None:
        """``sat_last`` of the given rows at their current r (the single network's `_count_saturated`)."""
        self.sat_last[rows] = np.count_nonzero(np.abs(self._dendrites(rows, self.s)) > SATURATED, axis=1)

    def step(self, u: np.ndarray | None = None, mask: np.ndarray | None = None,
             x: np.ndarray | None = None, drive: np.ndarray | None = None) -> np.ndarray:
        """Advance every network by one dt. ``u`` (M, n_out): the references; ``mask`` (M,) bool:
        which rows got one this step (default: every row if ``u`` is given, none if it is None).
        Rows outside ``mask`` ignore their ``u`` (may be NaN). ``x`` (M, n_in): predict mode's input
        currents; ``drive`` (M,) bool: predict mode's drive per row (default: every row, see the single
        network's ``drive``). Returns u_hat (M, n_out)."""
        o, n, p, mm, f = self.n_out, self.n, self.p, self.m, self.f
        ops = np.zeros(mm, dtype=np.int64)
        if u is not None:
            u = np.asarray(u, dtype=float)
            if u.shape != (mm, o):
                raise ValueError(f"u: must have shape ({mm}, {o}) (got {u.shape})")
            ref = np.ones(mm, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
            if ref.shape != (mm,):
                raise ValueError(f"mask: must have shape ({mm},) (got {ref.shape})")
            R = np.flatnonzero(ref)
            if R.size and not np.isfinite(u[R]).all():
                raise ValueError("u: the references must be finite numbers")
        else:
            ref = np.zeros(mm, dtype=bool)
            R = np.zeros(0, dtype=np.intp)
        learned0 = self.learned.copy()
        drv = np.ones(mm, dtype=bool) if drive is None or not self.predict else np.asarray(drive, dtype=bool)
        L = np.flatnonzero(learned0 & drv)  # the rows whose learned slow drive acts this step
        Ls = self._sel(L)
        s0 = self.s.copy()
        every = slice(None)
        # 1. learned slow drive and the leak
        if self.predict:
            psi = np.empty((mm, f))  # phi = [psi(r), u_hat / u_scale, x, 1]
            psi[:, :p] = np.tanh(self._dendrites(every, s0))
            psi[:, p:p + o] = (s0[:, None] * self.uhb) * (1.0 / self.u_scale)
            if self.n_in:
                psi[:, p + o:p + o + self.n_in] = x
            psi[:, -1] = 1.0
            ops += 3 * p + 2 * o
        else:
            psi = np.empty((mm, p)) if L.size else None
            if L.size:
                psi[Ls] = np.tanh(self._dendrites(Ls, s0))
                ops[Ls] += 3 * p
        self.c *= self.a
        self.Q *= self.a
        ops += 1 + o
        if L.size:
            self.Q[Ls] += self.dt * (self.W[Ls] * psi[Ls][:, None, :]).sum(axis=-1)
            ops[Ls] += (2 * o * f + 2 * o) if self.predict else (o * p + 2 * o)
        self.s *= self.a
        ops += 1
        need = np.zeros(0, dtype=np.intp)
        # 2-3. reference rows: error feedback and learning
        if R.size:
            R = self._sel(R)
            e = u[R] - self.s[R, None] * self.uhb[R]
            VR = self.c[R, None] * self.V0[R]
            VR += self._dtx(R, self.Q[R])
            target = self._dtx(R, e)
            ops[R] += 2 * o + 2 * n * o + n
            if self.mu_c:
                target -= self.mu_c * (self.s[R, None] * self.rb[R])
                ops[R] += 2 * n
            VR += self.g * (target - VR)
            ops[R] += 2 * n + 2 * o + 1
            self.V0[R] = VR
            ee = np.zeros(e.shape[0])
            for k in range(o):
                ee = ee + e[:, k] * e[:, k]
            upd = ee > self.err_thr2
            if self.predict:
                self._learn_predict(np.flatnonzero(ref), e, ee, upd, ops)
            else:
                U = np.flatnonzero(ref)[upd]
                if U.size:
                    U = self._sel(U)
                    if psi is None:
                        psi = np.empty((mm, p))
                    need = U[~learned0[U]] if isinstance(U, np.ndarray) else np.flatnonzero(~learned0)
                    if need.size:
                        psi[need] = np.tanh(self._dendrites(need, s0))
                        ops[need] += 3 * p
                    self.W[U] += (self.learn_rate * e[upd])[:, :, None] * psi[U][:, None, :]
                    ops[U] += o + 2 * o * p
                    self.weight_updates[U] += 1
                    self.learned[U] = True
        if self.predict:
            self.undriven[~ref & ~drv] = 1
            quiet = np.flatnonzero(~ref & drv)
            if quiet.size:
                quiet = self._sel(quiet)
                self.z[quiet] += psi[quiet] * self.dt  # the presynaptic trace since the last reference
                ops[quiet] += 2 * f
        # other rows: materialise when a spike is possible (exact bound) or the cap left one pending
        cand = ~ref & ((self.rho <= 0.0) | learned0)
        mat = np.zeros(mm, dtype=bool)
        if cand.any():
            pos = cand & (self.rho > 0.0)
            ops[pos] += 2 * o + 1
            qq = np.zeros(mm)
            for k in range(o):
                qq = qq + self.Q[:, k] * self.Q[:, k]
            mat = cand & ((self.rho <= 0.0) | (qq >= self.rho * self.rho))
            X = np.flatnonzero(mat)
            if X.size:
                X = self._sel(X)
                VX = self.c[X, None] * self.V0[X]
                VX += self._dtx(X, self.Q[X])
                self.V0[X] = VX
                ops[X] += n * o + 2 * n
        live_mask = ref | mat
        live = self._sel(np.flatnonzero(live_mask))
        n_live = mm if isinstance(live, slice) else live.size
        # 4. greedy spiking, one neuron per network at a time
        rows_log: list[np.ndarray] = []
        neurons_log: list[np.ndarray] = []
        if n_live:
            T = self.T
            if self.max_spikes > 0:
                diff = self.V0[live] - T[live]
                i = diff.argmax(axis=1)
                ops[live] += 2 * n
                go = diff[np.arange(n_live), i] > 0.0
                act = np.arange(mm)[live][go]
                i = i[go]
                Tb = self._T_block  # T with +inf where a row's neuron already fired this step (refractory)
                count = 0
                while act.size:
                    inv = 1.0 / self.s[act]
                    self.rb[act, i] += inv
                    self.xb[act] += inv[:, None] * self.Mden[act, i]
                    self.uhb[act] += inv[:, None] * self.D[act, :, i]
                    if self.G is not None:
                        self.V0[act] -= self.G[act, i]  # D^T D_i
                    else:
                        self.V0[act] -= self._dtx(act, self.D[act, :, i])  # the same sums, formed on the fly
                    self.V0[act, i] -= self.mu_c
                    Tb[act, i] = np.inf
                    ops[act] += 2 + p + o + n
                    rows_log.append(act)
                    neurons_log.append(i)
                    count += 1  # every row still in the loop has fired `count` spikes this step
                    if count >= self.max_spikes:
                        break
                    diff = self.V0[act] - Tb[act]
                    i = diff.argmax(axis=1)
                    ops[act] += 2 * n
                    go = diff[np.arange(act.size), i] > 0.0
                    act, i = act[go], i[go]
                if rows_log:
                    done_r, done_i = np.concatenate(rows_log), np.concatenate(neurons_log)
                    Tb[done_r, done_i] = T[done_r, done_i]
            self.c[live] = 1.0
            self.Q[live] = 0.0
            self.rho[live] = (np.minimum(T[live], T[live] - self.V0[live]) / self.d_norm[live]).min(axis=1)
            ops[live] += 4 * n
        if rows_log:  # the dendrites' saturation, recounted where a spike changed r (as the single network)
            self._count_saturated(np.unique(np.concatenate(rows_log)))
        self.dendrite_steps += p
        self.saturated_steps += self.sat_last
        small = np.flatnonzero(self.s < _RENORM_BELOW)
        if small.size:
            sc = self.s[small, None]
            self.rb[small] *= sc
            self.xb[small] *= sc
            self.uhb[small] *= sc
            self.s[small] = 1.0
            ops[small] += n + p + o
        self.steps += 1
        if rows_log:
            rows = np.concatenate(rows_log)
            neurons = np.concatenate(neurons_log)
            order = np.argsort(rows, kind="stable")
            self._fired_rows, self._fired_neurons = rows[order].astype(np.int64), neurons[order].astype(np.int64)
            self.spikes_last_step = np.bincount(rows, minlength=mm).astype(np.int64)
        else:
            self._fired_rows = self._fired_neurons = np.zeros(0, dtype=np.int64)
            self.spikes_last_step = np.zeros(mm, dtype=np.int64)
        self.spikes_total += self.spikes_last_step
        self.ops_last_step = ops
        self.ops_total += ops
        return self.s[:, None] * self.uhb

    def _learn_predict(self, rows: np.ndarray, e: np.ndarray, ee: np.ndarray, upd: np.ndarray,
                       ops: np.ndarray) -> None:
        """Predict mode's eq. 3 for the reference ``rows`` (e, ee, upd: theirs), as the single
        network's `_learn_predict`; resets their traces."""
        o, f = self.n_out, self.f
        held = self.undriven[rows] != 0  # held since their last reference: no learning
        self.undriven[rows] = 0
        upd = upd & ~held
        U = rows[upd]
        if U.size:
            zu = self.z[U]
            zz = (zu * zu).sum(axis=1)
            ops[U] += 2 * f + 1
            pos = zz > 0.0
            V, eV, eeV, zzV = U[pos], e[upd][pos], ee[upd][pos], zz[pos]
            if V.size:
                k = self.learn_gain / zzV
                big = eeV > self._clip2
                k[big] = k[big] * (self._clip / np.sqrt(eeV[big]))
                ops[V[big]] += 3
                if self.learn_decay:
                    self.W[V] *= self._keep
                    ops[V] += o * f
                self.W[V] += (k[:, None] * eV)[:, :, None] * self.z[V][:, None, :]
                ops[V] += o + 2 * o * f
                self.weight_updates[V] += 1
                if self.learn_gain > 0.0:
                    self.learned[V] = True
        self.z[rows] = 0.0
