"""The edge's spike-coding network (eq. 1-3): a fast, exact, seeded core and a literal reference.

The paper's network (Section II.A):

    u_hat = D r,          r' = -lam r + s                                            (decoder)
    J = 1/t int |u - u_hat|^2 + nu |r|_1 + mu |r|_2^2                                (1)
    sigma' = -lam sigma - Omega_f s + Omega_s psi(r) + k D^T e,   e = u - u_hat      (2)
    Omega_s' = eta psi(r) (D^T e)^T        (applied when |e| > error_threshold)      (3)
    psi(r) = tanh(M^T r + theta),   T_i = (|D_i|^2 + nu + mu) / 2,   Omega_f = D^T D + mu I

Two modes (``SNN.mode``). ``hold`` is the network above as printed. ``predict`` (the default)
makes eq. 2's slow connections learn the *dynamics* of the signal, following spike-coding
networks that learn dynamical systems -- Boerlin, Machens and Deneve 2013 (slow connections
``D^T A D`` implement ``x' = A x`` in a balanced spike-coding network), Bourdoukan and Deneve 2015
(those connections learned by a local rule, error times presynaptic activity, with error
feedback) and Alemi, Machens, Deneve and Slotine 2018 (nonlinear dynamics through nonlinear
dendrites ``psi`` and the same kind of rule) -- so that between references the output follows
how u would evolve (eq. 7: u' = -Kp v - Kv u + Kp v_flock) instead of holding:

    Omega_s phi,  phi = [psi(r), u_hat / u_scale, x, 1]                               (2')
    psi(r) = tanh(M^T r + theta),  M = D^T A,  A ~ dendrite_scale N(0, 1) / u_scale

the slow connections act on the dendrites, on the network's own rates read through the decoder
(linearly), on input currents ``x`` from what the edge senses (its velocity / v_max) and on a
bias; ``M = D^T A`` makes the dendrites read the rates through the decoder (M^T r = A^T u_hat),
so they stay in their working range (|input| <= ~3) however many spikes r has counted (hold's
M ~ N(0, 1) on the raw counts saturates 95-99 % of dendrite-steps). In the derivative form the
issue's "position relative to where the last reference found it" and "time since that
reference" enter through their rates of change: v and the bias.

Discretisation (ours; the paper gives none). One call of `step` advances dt:

1. Slow drive and leak. ``V <- a V + dt Omega_s psi(r)`` (predict: ``Omega_s phi``, phi at the
   start of the step) with ``a = exp(-lam dt)``, psi taken at the r of the start of the step; then
   ``r <- a r`` (exact decay of the synaptic kernel between spikes). Predict, with ``drive=False``
   (an edge that has heard nothing for longer than the reference gap it learned on): no slow drive,
   the output holds.
2. Error feedback, only at a step where a reference u arrived. The membrane is kept in spike-coding
   form, ``V = D^T e - mu' r`` being the value the greedy optimum of eq. 1 needs. The feedback term
   k D^T e of eq. 2 *relaxes* V toward that value with the exact per-step gain of a first-order lag,
   ``V <- V + g (D^T e - mu' r - V)``, ``g = 1 - exp(-k dt)``. Why: the literal explicit-Euler step
   adds k dt D^T e = 5 D^T e per step (k = 500, dt = 0.01), which re-adds the residual error every
   step; the team measured that it limit-cycles or diverges. A gain g < 1 is stable
   (`tests/test_snn.py::test_stable_long_run`).
3. Eq. 3 learning at a reference step when |e| > error_threshold:
   ``Omega_s += eta dt (D^T e) psi^T``. Every update is D^T times an n_out x P matrix and Omega_s
   starts at 0, so we keep ``Omega_s = D^T W`` exactly with ``W += eta dt outer(e, psi)``.
   With the paper's eta (1e-2, 1e-3) the learned drive stays small: between references the
   network mostly holds its output, like a coder that holds the last u, plus its spike floor.
   Predict: the rule is eq. 3's, error times presynaptic activity, with the presynaptic activity
   the trace ``z = sum dt phi`` over the steps since the last reference (the activity that made
   this error: u_hat moved by W z since then, so -e z^T is the exact gradient of |e|^2 / 2 in W),
   normalised by |z|^2 (normalised least mean squares) and robust to the law's jumps:
   ``W <- (1 - learn_decay) W + learn_gain e' z^T / |z|^2``, ``e' = e min(1, LEARN_CLIP thr / |e|)``,
   at each reference with |e| > error_threshold whose interval was driven; the trace then
   restarts. (The paper's eta, in these units ~1e4 below a rate that learns within a run, is
   hold mode's.)
4. Greedy spiking (Boerlin-style) with a refractory step: while some neuron that has not fired
   in this step has ``V_i - T_i > 0``, the arg-max of them fires one spike, a Dirac delta:
   ``r_i += 1``, ``V -= Omega_f[:, i]`` (its fast-weight column), u_hat += D_i. The membrane is
   re-checked after every spike, so each spike lowers the cost of eq. 1 and no two neurons fire
   for the same error; a neuron that fired cannot fire again in the same step (at most one spike
   per neuron per step, as the paper's utilization -- spikes over N x steps -- assumes and as a
   neuromorphic chip's refractory period has it). So u_hat moves at most ~N |D_i| / 4 per step
   (the neurons whose D_i points along the error, ~half of them, each adding ~|D_i| cos); neurons
   left above threshold fire on the next steps, reference or not. ``max_spikes_per_step``
   (default N, which the refractory rule never exceeds) caps the spikes of a step further.
   The authors' variant (every neuron above threshold fires at most once, r += dt per spike) was
   measured to leave a dead zone ~50x one output step and a lagging, oscillating output.

Units. r counts spikes (a spike adds 1, not dt), so D is the output change of one spike:
``D = decoder_scale * N(0, 1)`` (the paper samples N(0, 1); the scale is our unit choice and sets
the quantisation floor ~|D_i|/2 against the spike count ~ total variation of u / |D_i|). The
paper's costs are per unit of r*dt (the authors' convention, a spike adds dt), so in our units
``nu' = nu dt`` and ``mu' = mu dt^2`` (the greedy threshold that minimises eq. 1 for one spike).
The paper's D ~ N(0, 1) with r += dt per spike is decoder_scale = dt here. With nu' = nu literally
(``literal_costs=True``) the floor (nu + mu) / (2 |D_i|) swamps the signal and RMSE is 60-75x the
hold coder's (benchmarks/snn_tracking.py --literal-costs). The residual error left after the
greedy loop is ~|D_i|/2 + nu'/(2 |D_i|): the quantisation floor against the spike count; the
scale follows from the envelope (`common.scenario.derived_decoder_scale`: the slew the
refractory network needs to follow the law) unless a scenario sets it.

Cost follows activity (the fast core). r, M^T r and D r are kept as ``scale * base`` so a step's
decay is one scalar multiply and a spike updates one entry / one row. Between materialisations V
is kept as ``c V0 + D^T Q`` with the learned drive accumulated in the n_out space (Q); V is only
materialised at a reference step or when a spike is possible, which the exact bound
``|Q| >= min_i min(T_i, T_i - V0_i) / |D_i|`` decides (V0: V at the last materialisation; since
c <= 1, V_i = c V0_i + D_i^T Q stays below T_i while that bound holds). So a quiet step (no
reference, no spike) costs a few scalar ops while W == 0, and O(P n_out) once learning has
happened, against O(N n_out) and more for an active step. `ops_*` count the arithmetic actually
performed (a multiply-add, elementwise op, comparison or tanh counts 1).

`LiteralSpikeCodingNetwork` computes the same discretisation the obvious way (full N x P Omega_s,
full M^T r, psi and V every step) and is the test oracle for the fast core.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.scenario import SNN, Scenario, Schedule, derived_error_threshold

LEARN_CLIP = 4.0  # predict: eq. 3 counts an error beyond this many thresholds as this many (a jump of the law)
SATURATED = 3.0  # a dendrite with |input| above this is saturated (tanh within 0.5 % of +-1)
_RENORM_BELOW = 1e-3  # rescale the lazy r/M^T r/D r bases when their scalar decays below this


def _draw(params: SNN, n_out: int, seed: int | Sequence[int], u_scale: float = 1.0
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fixed random matrices from the seed: D (n_out x N), M (N x P), theta (P,) and A.

    hold: M ~ dendrite_scale N(0, 1), applied to the raw rates r; A is empty (0 x P). predict: the
    dendrites read the rates through the decoder, M = D^T A with A (n_out x P) ~ dendrite_scale
    N(0, 1) / u_scale, so M^T r = A^T u_hat stays O(1) however many spikes r has counted. M is
    formed elementwise (sum_k D[k]^T A[k] in order k, no BLAS) so every host gets the same bits
    (the cloud's mirror of an edge's network must equal it)."""
    if params.decoder_scale is None:
        raise ValueError("snn.decoder_scale: not set (common.scenario derives it from the envelope)")
    rng = np.random.default_rng(seed)
    d = params.decoder_scale * rng.standard_normal((n_out, params.neurons))
    if params.mode == "predict":
        a = params.dendrite_scale * rng.standard_normal((n_out, params.dendrites)) / u_scale
        m = d[0][:, None] * a[0]
        for k in range(1, n_out):
            m += d[k][:, None] * a[k]
    else:
        m = params.dendrite_scale * rng.standard_normal((params.neurons, params.dendrites))
        a = np.zeros((0, params.dendrites))
    theta = params.theta_scale * rng.standard_normal(params.dendrites)
    return d, m, theta, a


def _threshold(params: SNN, n_out: int) -> float:
    """eq. 3's gate |e| > threshold: the scenario's, or derived from D's scale."""
    if params.error_threshold is not None:
        return params.error_threshold
    return derived_error_threshold(params.decoder_scale, n_out)


def _costs(params: SNN, dt: float, literal: bool) -> tuple[float, float]:
    """(nu', mu') of eq. 1 in spike units of r: nu dt, mu dt^2 (or the literal nu, mu)."""
    return (params.nu, params.mu) if literal else (params.nu * dt, params.mu * dt * dt)


_NO_SPIKES = np.zeros(0, dtype=np.int64)
_NO_SPIKES.setflags(write=False)


def _finite_list(u: np.ndarray | Sequence[float], n_out: int) -> list[float]:
    """``u`` (shape (n_out,)) as a list of n_out finite floats, or ValueError."""
    u_arr = np.asarray(u, dtype=float)
    ul = u_arr.tolist() if u_arr.shape == (n_out,) else None
    if ul is None or not all(map(math.isfinite, ul)):
        raise ValueError(f"u: must be {n_out} finite numbers (got {u!r})")
    return ul


class SpikeCodingNetwork:
    """Fast exact core of the discretised eq. 1-3 (see the module docstring).

    Arithmetic form (issue 7). Every product with D or W is written elementwise in a fixed order,
    never through BLAS: ``D^T x = sum_k D[k] x_k`` (k = 0, 1, 2 in turn), ``W psi`` is
    ``(W * psi).sum(axis=1)``, ``|x|^2 = x_0^2 + x_1^2 + x_2^2``, and the fast-weight column of
    a spike, ``Omega_f[:, i] = D^T D_i + mu' e_i``, is applied as ``V -= G[i]; V_i -= mu'`` with
    ``G = D^T D`` formed by the same elementwise sums. The same operations on stacked arrays give
    the same bits, so `common.snn_batch.SpikeCodingNetworkBatch` (M of these stepped at once)
    reproduces M separate instances exactly. With small n_out this costs about as many numpy
    calls as the BLAS form.

    Call overhead. At n_out = 3 a numpy call costs far more than its arithmetic, so the n_out-sized
    state (Q, uhb) is held as Python floats (the `Q` and `uhb` properties give and take arrays, for
    checkpoints and tests) and the N-sized work of a step runs in preallocated scratch arrays. A
    Python float operation is the same IEEE double operation as numpy's, so the bits are unchanged.
    """

    def __init__(self, params: SNN, dt: float, n_out: int = 3, seed: int | Sequence[int] = 0,
                 max_spikes_per_step: int | None = None, literal_costs: bool = False, n_in: int = 0,
                 u_scale: float = 1.0) -> None:
        if dt <= 0:
            raise ValueError(f"dt: must be > 0 (got {dt})")
        if n_out < 1:
            raise ValueError(f"n_out: must be >= 1 (got {n_out})")
        if n_in < 0 or u_scale <= 0:
            raise ValueError(f"n_in, u_scale: must be >= 0 and > 0 (got {n_in}, {u_scale})")
        self.params, self.dt, self.n_out = params, float(dt), int(n_out)
        self.predict = params.mode == "predict"
        self.n_in, self.u_scale = (int(n_in), float(u_scale)) if self.predict else (0, 1.0)
        n = self.n = params.neurons
        self.p = params.dendrites
        self.D, self.M, self.theta, self.A = _draw(params, n_out, seed, self.u_scale)
        self.nu_c, self.mu_c = _costs(params, dt, literal_costs)
        self._derive()
        self.a = math.exp(-params.lam * dt)  # per-step leak of r and V
        self.g = 1.0 - math.exp(-params.k * dt)  # per-step gain of the error feedback
        self.learn_rate = params.eta * dt
        self.learn_gain = params.learn_gain
        self.learn_decay = params.learn_decay
        self._keep = 1.0 - params.learn_decay
        self._clip = LEARN_CLIP * _threshold(params, n_out)
        self._clip2 = self._clip * self._clip
        self.err_thr2 = _threshold(params, n_out) ** 2
        self.max_spikes = n if max_spikes_per_step is None else int(max_spikes_per_step)
        # lazy state: r = s*rb, M^T r = s*xb, D r = s*uhb; V = c*V0 + D^T Q
        self.s = 1.0
        self.rb = np.zeros(n)
        self.xb = np.zeros(self.p)
        self._uh = [0.0] * n_out  # uhb
        self.c = 1.0
        self.V0 = np.zeros(n)
        self._q = [0.0] * n_out  # Q
        self.rho = self._rho_T  # |Q| below this: no neuron can reach threshold
        f = self.f = self.p + (n_out + self.n_in + 1 if self.predict else 0)  # presynaptic inputs of Omega_s
        self.W = np.zeros((n_out, f))  # Omega_s = D^T W
        self.z = np.zeros(f)  # predict: the presynaptic trace sum dt phi since the last reference
        self.learned = False
        self.steps = 0
        self.spikes_total = 0
        self.spikes_last_step = 0
        self.fired_last_step = _NO_SPIKES
        self.weight_updates = 0
        self.ops_total = 0
        self.ops_last_step = 0
        self.dendrite_steps = 0  # dendrite-steps seen, and those with |M^T r + theta| > SATURATED
        self.saturated_steps = 0
        self.sat_last = 0  # saturated dendrites at the r of the last spike (`_count_saturated`)
        self.undriven = 0  # predict: 1 if the output was held (drive=False) since the last reference
        # the ops of a step's fixed parts: the leak (c, Q, s); the learned drive (psi, W psi, Q);
        # a reference's feedback (e, D^T Q and D^T e, V), its relaxation and the |e| test
        o, p = n_out, self.p
        self._ops_leak = 2 + o
        self._ops_drive = 3 * p + o * p + 2 * o
        self._ops_ref = (2 * o + 2 * n * o + n) + 2 * n + (2 * o + 1)
        # predict: the dendrites and phi (s0 xb + theta, tanh, u_hat / u_scale)
        self._ops_phi = 3 * p + 2 * o
        self._ops_wphi = 2 * o * f + 2 * o
        self._count_saturated()  # at r = 0: |theta| > SATURATED

    def _derive(self) -> None:
        """Quantities fixed by D: thresholds T, |D_i|, the rows of D, and the step's scratch arrays."""
        self.T = 0.5 * (np.einsum("ij,ij->j", self.D, self.D) + self.nu_c + self.mu_c)  # thresholds
        self._T_block = self.T.copy()  # the greedy loop's thresholds: +inf where a neuron already fired
        self.d_norm = np.sqrt(np.einsum("ij,ij->j", self.D, self.D))
        self._rho_T = float(np.min(self.T / self.d_norm))  # rho at V = 0
        self._rows = list(self.D)  # D[k] views, for D^T x = sum_k D[k] x_k
        self._cols = self.D.T.tolist()  # D[:, i] as floats: a spike's change of uhb
        # G = D^T D by the same elementwise sums: row i is D^T D_i, the fast-weight column of a
        # spike of neuron i without its mu' e_i part (G is symmetric; rows are contiguous)
        g = self._rows[0][:, None] * self._rows[0]
        for row in self._rows[1:]:
            g += row[:, None] * row
        self.G = g
        # a reference step's two D^T products (of Q and e) in one pass: D2[j] = D, X[j, k] = x_jk
        o, n = self.D.shape
        self._D2 = np.stack([self.D, self.D])  # (2, n_out, N)
        self._prod = np.empty_like(self._D2)
        self._prod_k = [self._prod[:, k] for k in range(o)]  # (2, N) views, summed in order k
        self._acc = np.empty((2, n))  # [D^T Q, D^T e]
        self._tmp = np.empty(n)
        self._psi = np.empty(self.M.shape[1])
        f = self.p + (o + self.n_in + 1 if self.predict else 0)
        self._phi = np.empty(f)
        self._wpsi = np.empty((o, f))
        self._arg = np.empty(self.p)
        self._absarg = np.empty(self.p)
        self._sat = np.empty(self.p, dtype=bool)
        self._zstep = np.empty(f)

    def _dendrites(self, s0: float) -> np.ndarray:
        """The dendrites' input M^T r + theta at the r of the step's start, s0 xb + theta (scratch,
        valid until the next call; in predict mode M^T r = A^T u_hat)."""
        arg = np.multiply(self.xb, s0, out=self._arg)
        arg += self.theta
        return arg

    def _count_saturated(self) -> None:
        """``sat_last``: how many dendrites have |M^T r + theta| > `SATURATED` at the current r."""
        arg = self._dendrites(self.s)
        np.abs(arg, out=self._absarg)
        self.sat_last = int(np.count_nonzero(np.greater(self._absarg, SATURATED, out=self._sat)))

    # ------------------------------------------------------------------ outputs

    @property
    def Q(self) -> np.ndarray:
        return np.array(self._q)

    @Q.setter
    def Q(self, value: np.ndarray) -> None:
        self._q = np.asarray(value, dtype=float).tolist()

    @property
    def uhb(self) -> np.ndarray:
        return np.array(self._uh)

    @uhb.setter
    def uhb(self, value: np.ndarray) -> None:
        self._uh = np.asarray(value, dtype=float).tolist()

    @property
    def u_hat(self) -> np.ndarray:
        s = self.s
        return np.array([s * x for x in self._uh])

    @property
    def r(self) -> np.ndarray:
        return self.s * self.rb

    @property
    def V(self) -> np.ndarray:
        """The membrane (materialised on demand; not counted in ops)."""
        return self._materialise()

    @property
    def Omega_s(self) -> np.ndarray:
        return self.D.T @ self.W

    @property
    def Omega_f(self) -> np.ndarray:
        """The fast weights D^T D + mu' I (formed on demand; the step uses one column per spike)."""
        return self.D.T @ self.D + self.mu_c * np.eye(self.n)

    def dense_ann_ops_per_step(self) -> int:
        """MACs of a dense recurrent ANN with the same weights evaluated every step: encoder D^T e
        (N n_out), fast recurrence Omega_f (N^2), dendrites M^T r (N P), slow Omega_s psi (N P, and
        N per input current in predict mode), decoder D r (n_out N), plus N elementwise activations."""
        n, p, o = self.n, self.p, self.n_out
        return n * o + n * n + n * p + n * self.f + o * n + n

    # ------------------------------------------------------------------ dynamics

    def _dtx(self, x: list[float]) -> np.ndarray:
        """D^T x as sum_k D[k] x_k, in order k = 0, 1, ... (a fresh array)."""
        rows = self._rows
        acc = rows[0] * x[0]
        for k in range(1, len(rows)):
            acc += rows[k] * x[k]
        return acc

    def step(self, u: np.ndarray | None, x: np.ndarray | Sequence[float] | None = None,
             drive: bool = True) -> np.ndarray:
        """Advance one dt (eq. 1-3); ``u`` is the reference if one arrived this step, else None;
        ``x`` (predict mode, ``n_in`` numbers): the input currents of what the edge senses;
        ``drive`` (predict mode): False holds the output (no slow drive, no trace), and the next
        reference does not learn (its error is not the prediction's)."""
        o, n, p = self.n_out, self.n, self.p
        a = self.a
        # 1. learned slow drive (eq. 2's Omega_s psi), accumulated in the n_out space, and the leak
        s0 = self.s  # psi is taken at the r of the start of the step
        learned = self.learned
        self.c *= a
        psi = None
        if self.predict:
            # phi = [psi(r), u_hat / u_scale, x, 1], all at the step's start
            phi = self._phi
            np.tanh(self._dendrites(s0), out=phi[:p])
            inv = 1.0 / self.u_scale
            phi[p:p + o] = [s0 * y * inv for y in self._uh]
            if self.n_in:
                phi[p + o:p + o + self.n_in] = x
            phi[-1] = 1.0
            psi = phi
            ops = self._ops_leak + self._ops_phi
            if learned and drive:
                w = np.add.reduce(np.multiply(self.W, phi, out=self._wpsi), 1).tolist()  # = (W * phi).sum(axis=1)
                dt = self.dt
                q = self._q = [y * a + dt * v for y, v in zip(self._q, w, strict=True)]  # Q <- a Q + dt W phi
                ops += self._ops_wphi
            else:
                q = self._q = [y * a for y in self._q]
        elif learned:
            psi = self._psi
            np.tanh(self._dendrites(s0), out=psi)  # tanh(s0 xb + theta)
            w = np.add.reduce(np.multiply(self.W, psi, out=self._wpsi), 1).tolist()  # = (W * psi).sum(axis=1)
            dt = self.dt
            q = self._q = [y * a + dt * v for y, v in zip(self._q, w, strict=True)]  # Q <- a Q + dt W psi
            ops = self._ops_leak + self._ops_drive
        else:
            q = self._q = [y * a for y in self._q]
            ops = self._ops_leak
        s = self.s = s0 * a
        uh = self._uh
        v_live = False
        V = self.V0
        if u is not None:
            # 2. error feedback: relax V toward D^T e - mu' r with gain g
            el = [y - s * v for y, v in zip(_finite_list(u, o), uh, strict=True)]  # e = u - u_hat
            V, target = self._materialise_with(el)
            ops += self._ops_ref
            tmp = self._tmp
            if self.mu_c:
                np.multiply(self.rb, s, out=tmp)
                tmp *= self.mu_c
                target -= tmp  # target -= mu' r
                ops += 2 * n
            target -= V
            target *= self.g
            V += target  # V += g (target - V)
            v_live = True
            # 3. eq. 3, factored: Omega_s += rate (D^T e) pre^T  <=>  W += rate e pre^T
            ee = 0.0
            for y in el:
                ee = ee + y * y
            if self.predict:
                ops += self._learn_predict(el, ee)
            elif ee > self.err_thr2:
                if psi is None:
                    psi = np.tanh(self._dendrites(s0))
                    ops += 3 * p
                lr = self.learn_rate
                self.W += np.array([lr * y for y in el])[:, None] * psi  # np.outer, elementwise
                ops += o + 2 * o * p
                self.weight_updates += 1
                self.learned = True
        else:
            if self.predict:
                if drive:  # the trace of the presynaptic activity since the last reference
                    self.z += np.multiply(psi, self.dt, out=self._zstep)
                    ops += 2 * self.f
                else:
                    self.undriven = 1
            if self.rho <= 0.0 or learned:
                # rho <= 0: the spike cap left neurons above threshold; else an exact bound on V - T
                if self.rho > 0.0:
                    ops += 2 * o + 1
                    qq = 0.0
                    for y in q:
                        qq = qq + y * y
                if self.rho <= 0.0 or qq >= self.rho * self.rho:
                    V = self._materialise()
                    ops += n * o + 2 * n
                    v_live = True
        # 4. greedy spiking, one neuron at a time
        fired = _NO_SPIKES
        if v_live:
            T = self.T
            diff = self._tmp
            if self.max_spikes > 0:
                np.subtract(V, T, out=diff)
                i = int(diff.argmax())
                ops += 2 * n
            if self.max_spikes > 0 and diff[i] > 0.0:
                fired_l: list[int] = []
                M, G, cols, mu_c, rb, xb = self.M, self.G, self._cols, self.mu_c, self.rb, self.xb
                Tb = self._T_block  # T with +inf at the neurons that fired this step (refractory)
                cap = self.max_spikes
                inv = 1.0 / s  # a spike adds 1 to r = s rb
                while True:
                    rb[i] += inv
                    xb += inv * M[i]
                    uh = [y + inv * v for y, v in zip(uh, cols[i], strict=True)]  # uhb += inv D[:, i]
                    V -= G[i]  # Omega_f[:, i] = D^T D_i + mu' e_i
                    V[i] -= mu_c
                    Tb[i] = math.inf
                    ops += 2 + p + o + n
                    fired_l.append(i)
                    if len(fired_l) >= cap:
                        break
                    np.subtract(V, Tb, out=diff)
                    i = int(diff.argmax())
                    ops += 2 * n
                    if diff[i] <= 0.0:
                        break
                fired = np.array(fired_l, dtype=np.int64)
                Tb[fired] = T[fired]
            self.V0, self.c = V, 1.0
            self._q = [0.0] * o
            # rho = min_i min(T_i, T_i - V_i) / |D_i|; dividing by |D_i| > 0 is monotone, so this is
            # min(min_i T_i / |D_i|, min_i (T_i - V_i) / |D_i|), the first term fixed by D (ops: as written)
            np.subtract(T, V, out=diff)
            diff /= self.d_norm
            self.rho = min(float(np.minimum.reduce(diff)), self._rho_T)
            ops += 4 * n
        # the dendrites' saturation: recounted where a spike changed r, held in between (the
        # rates' decay between spikes, a = exp(-lam dt) per step, hardly moves them)
        if fired.size:
            self._count_saturated()
        self.dendrite_steps += p
        self.saturated_steps += self.sat_last
        if s < _RENORM_BELOW:
            self.rb *= s
            self.xb *= s
            uh = [y * s for y in uh]
            s = self.s = 1.0
            ops += n + p + o
        self._uh = uh
        self.steps += 1
        self.fired_last_step = fired
        k = fired.size
        self.spikes_last_step = k
        self.spikes_total += k
        self.ops_last_step = ops
        self.ops_total += ops
        return np.array([s * y for y in uh])

    def _learn_predict(self, el: list[float], ee: float) -> int:
        """Eq. 3 in predict mode at a reference step: normalised least mean squares on the trace z,
        ``W <- (1 - learn_decay) W + learn_gain e' z^T / |z|^2``, with e' = e clipped to
        `LEARN_CLIP` thresholds; only when |e| > error_threshold. Resets the trace. Returns the ops."""
        z = self.z
        ops = 0
        if self.undriven:  # the output held since the last reference: nothing predicted, nothing to learn
            self.undriven = 0
        elif ee > self.err_thr2:
            zz = float(np.add.reduce(np.multiply(z, z)[None, :], 1)[0])  # |z|^2 (the batch's row sums)
            ops += 2 * self.f + 1
            if zz > 0.0:
                k = self.learn_gain / zz
                if ee > self._clip2:
                    k = k * (self._clip / math.sqrt(ee))  # e' = e (clip / |e|)
                    ops += 3
                if self.learn_decay:
                    self.W *= self._keep
                    ops += self.n_out * self.f
                self.W += np.array([k * y for y in el])[:, None] * z  # np.outer, elementwise
                ops += self.n_out + 2 * self.n_out * self.f
                self.weight_updates += 1
                self.learned = self.learned or self.learn_gain > 0.0
        z[:] = 0.0
        return ops

    def _materialise(self) -> np.ndarray:
        """V = c V0 + D^T Q as a fresh array (the caller counts the ops)."""
        out = self.c * self.V0
        out += self._dtx(self._q)
        return out

    def _materialise_with(self, e: list[float]) -> tuple[np.ndarray, np.ndarray]:
        """(c V0 + D^T Q, D^T e): the two D^T products of a reference step in one pass over D
        (row 0 of the (2, N) accumulator is D^T Q, row 1 D^T e; the same per-element sums as
        `_dtx`). Both are scratch: V0 is scaled in place (the step replaces it by the result),
        D^T e is valid until the next call."""
        o = self.n_out
        prod, pk, acc = self._prod, self._prod_k, self._acc
        np.multiply(self._D2, np.array(self._q + e).reshape(2, o, 1), out=prod)
        if o == 1:
            acc[...] = pk[0]
        else:
            np.add(pk[0], pk[1], out=acc)
            for b in pk[2:]:
                acc += b
        out = self.V0
        out *= self.c
        out += acc[0]
        return out, acc[1]

    # ------------------------------------------------------------------ checkpoints

    _ARRAYS = ("D", "M", "theta", "A", "rb", "xb", "uhb", "V0", "Q", "W", "z")
    _SCALARS = ("s", "c", "rho")
    _COUNTERS = ("steps", "spikes_total", "spikes_last_step", "weight_updates", "ops_total", "ops_last_step",
                 "dendrite_steps", "saturated_steps", "sat_last", "undriven")
    # absent from older checkpoints
    _SINCE = {"A": None, "z": None, "dendrite_steps": 0, "saturated_steps": 0, "sat_last": 0, "undriven": 0}

    def state_dict(self) -> dict[str, np.ndarray | int | float]:
        """Everything needed to resume bit-identically (weights, lazy r / V state, counters)."""
        d: dict[str, np.ndarray | int | float] = {k: getattr(self, k).copy() for k in self._ARRAYS}
        d.update({k: float(getattr(self, k)) for k in self._SCALARS})
        d.update({k: int(getattr(self, k)) for k in self._COUNTERS})
        d["learned"] = int(self.learned)
        d["fired_last_step"] = self.fired_last_step.copy()
        return d

    def load_state_dict(self, d: dict[str, np.ndarray | int | float]) -> None:
        for k in self._ARRAYS:
            if k not in d and k in self._SINCE:
                continue
            arr = np.array(d[k], dtype=float)
            if arr.shape != getattr(self, k).shape:
                raise ValueError(f"state_dict[{k!r}]: shape {arr.shape} != {getattr(self, k).shape}")
            setattr(self, k, arr)
        for k in self._SCALARS:
            setattr(self, k, float(d[k]))  # type: ignore[arg-type]
        for k in self._COUNTERS:
            setattr(self, k, int(d.get(k, self._SINCE.get(k, 0))))  # type: ignore[call-overload]
        self.learned = bool(d["learned"])
        self.fired_last_step = np.array(d.get("fired_last_step", []), dtype=np.int64)
        self._derive()  # derived from D


class LiteralSpikeCodingNetwork:
    """Slow reference of the same discretisation: explicit r, V, psi, full N x P (N x F) Omega_s each step."""

    def __init__(self, params: SNN, dt: float, n_out: int = 3, seed: int | Sequence[int] = 0,
                 max_spikes_per_step: int | None = None, literal_costs: bool = False, n_in: int = 0,
                 u_scale: float = 1.0) -> None:
        self.params, self.dt = params, float(dt)
        self.predict = params.mode == "predict"
        self.n_in, self.u_scale = (n_in, u_scale) if self.predict else (0, 1.0)
        n = params.neurons
        self.D, self.M, self.theta, _ = _draw(params, n_out, seed, self.u_scale)
        nu_c, mu_c = _costs(params, dt, literal_costs)
        self.mu_c = mu_c
        self.threshold = _threshold(params, n_out)
        self.T = np.array([(self.D[:, i] @ self.D[:, i] + nu_c + mu_c) / 2 for i in range(n)])
        self.Omega_f = self.D.T @ self.D + mu_c * np.eye(n)
        f = params.dendrites + (n_out + self.n_in + 1 if self.predict else 0)
        self.Omega_s = np.zeros((n, f))
        self.z = np.zeros(f)
        self.r = np.zeros(n)
        self.V = np.zeros(n)
        self.u_hat = np.zeros(n_out)
        self.max_spikes = n if max_spikes_per_step is None else int(max_spikes_per_step)
        self.spikes_total = 0
        self.weight_updates = 0
        self.saturated_steps = 0
        self.undriven = False

    def step(self, u: np.ndarray | None, x: np.ndarray | Sequence[float] | None = None,
             drive: bool = True) -> np.ndarray:
        p = self.params
        a = math.exp(-p.lam * self.dt)
        arg = self.M.T @ self.r + self.theta
        self.saturated_steps += int(np.sum(np.abs(arg) > SATURATED))
        psi = np.tanh(arg)
        if self.predict:  # the slow connections' inputs: dendrites, the decoded rates, the senses, a bias
            phi = np.concatenate([psi, self.D @ self.r / self.u_scale, np.asarray(x, float).reshape(-1)[:self.n_in],
                                  [1.0]])
        else:
            phi = psi
        drive = drive or not self.predict
        self.V = a * self.V + (self.dt * (self.Omega_s @ phi) if drive else 0.0)  # eq. 2: leak + slow drive
        self.r = a * self.r  # r' = -lam r between spikes
        self.u_hat = self.D @ self.r
        if u is not None:
            e = np.asarray(u, dtype=float) - self.u_hat
            g = 1.0 - math.exp(-p.k * self.dt)
            self.V = self.V + g * (self.D.T @ e - self.mu_c * self.r - self.V)  # eq. 2: k D^T e
            if self.undriven:
                self.undriven = False
            elif np.linalg.norm(e) > self.threshold:  # eq. 3
                if not self.predict:
                    self.Omega_s += p.eta * self.dt * np.outer(self.D.T @ e, psi)
                    self.weight_updates += 1
                elif self.z @ self.z > 0:
                    clip = LEARN_CLIP * self.threshold
                    e = e * min(1.0, clip / np.linalg.norm(e))
                    self.Omega_s = (1 - p.learn_decay) * self.Omega_s + (
                        p.learn_gain / (self.z @ self.z) * np.outer(self.D.T @ e, self.z))
                    self.weight_updates += 1
            self.z = np.zeros_like(self.z)
        elif self.predict and drive:
            self.z = self.z + self.dt * phi
        elif self.predict:
            self.undriven = True
        fired = np.zeros(len(self.T), dtype=bool)  # one spike per neuron per step
        for _ in range(self.max_spikes):
            i = int(np.argmax(np.where(fired, -np.inf, self.V - self.T)))
            if fired[i] or self.V[i] - self.T[i] <= 0:
                break
            fired[i] = True
            self.r[i] += 1.0
            self.V = self.V - self.Omega_f[:, i]
            self.u_hat = self.D @ self.r
            self.spikes_total += 1
        return self.u_hat.copy()


# --------------------------------------------------------------------------- one UAV's network

SENSED = 3  # predict mode's input currents from what the UAV senses: its velocity / v_max


def snn_seed(scenario: Scenario, uav_id: int) -> list[int]:
    """A UAV's SNN seed: a function of the scenario seed and the UAV id only (same in sim, fleet and
    the cloud's mirror of the edge)."""
    return [scenario.seed, 3, uav_id]


def edge_network(scenario: Scenario, uav_id: int) -> SpikeCodingNetwork:
    """UAV ``uav_id``'s network: its seed, the envelope's u_max as the dendrites' scale and `SENSED`
    input currents (`edge_inputs`)."""
    return SpikeCodingNetwork(scenario.snn, scenario.dt, n_out=3, seed=snn_seed(scenario, uav_id), n_in=SENSED,
                              u_scale=scenario.control.u_max)


def reference_gap(schedule: Schedule) -> int:
    """The most steps a schedule leaves between two references of a UAV that hears them all: its
    period, or the heartbeat of the event-driven kinds."""
    return schedule.max_silence if schedule.kind in ("event", "predict") else schedule.period


def edge_inputs(scenario: Scenario, v: np.ndarray, silent_steps: int) -> tuple[np.ndarray, bool]:
    """What an edge's network gets besides its reference at a step: the input currents (velocity /
    v_max) and whether it drives its prediction -- only within the reference gap it learned on
    (`reference_gap`); a UAV that has heard nothing for longer holds its output (measured: the
    learned dynamics flown open loop for seconds drift, README)."""
    return v * (1.0 / scenario.control.v_max), silent_steps <= reference_gap(scenario.schedule)
