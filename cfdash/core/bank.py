"""The structural bank: which blocks of the model should reorganise after a surprise, decided by data.

What data can tell apart lives in output space. With (A0, B0, C0) the model as it stands when the bank
opens (a later shift is diagnosed against the model already adapted to an earlier one), the samples
(y[t], u[t], y[t+1]) that follow are explained by y[t+1] ~= F y[t] + G u[t], and the model at the event
predicts F0 = C0 A0 C0^-1, G0 = C0 B0. The hypotheses and their output-space families:

    name   adapts   family                                       k (free numbers)
    none   -        F = F0,            G = G0                     0
    gain   -        F = F0,            G = g G0 (g scalar)        1   (loop gain: sensor OR actuator)
    B      B        F = F0,            G free                     2   (actuator gain and routing)
    A      A        F free,            G = G0                     4   (dynamics)
    C      C        F = C A0 C^-1,     G = C B0                   4|1 (sensor: a mixture of sub-families,
                                                                       C general, C = g C0, or one row of C0
                                                                       times g)
    B+C    B, C     F = C A0 C^-1,     G free                     3   (a uniform or one-channel sensor
                                                                       gain with an actuator change)
    A+B    A, B     F free,            G free                     6   (optional: dynamics and actuator)

Equivalences (exact for a linear model, whatever the data): a sensor change commuting with A0
(C = a I + b A0) leaves F = F0 and moves G anywhere in R^2, so B is nested in C, and a uniform sensor
gain C = g I is the same output-space model as an actuator gain B = g B0 ("gain"); "B+C" spans the same
family as C (F on the similarity orbit of F0, any G) after the change, but not at the onset (`B+C` is
scored, with its sensor restricted to a uniform or one-channel gain: 3 numbers), "A+C" the same as A+B
(not scored); and an A change that keeps the eigenvalues (a similarity transform of A0) is also a C
change after the change. The paper's obs-drift change C0 + dC nearly commutes with A1 (F moves by 0.008, G by 0.028),
so it is nearly an actuator change in output space, and so is a sensor rotation.

These equivalences hold after the change. At the change they do not: the true state is continuous, so a
sensor change makes y jump at once while a change of A or B shows only through the next state. The
onset term (`_ell`) scores the samples around the event with the change point marginalised, and is what
tells an abrupt sensor change from an actuator or dynamics change with the same (F, G) after it
(docs/reorganisation.md has the numbers). Where no onset is seen (a gradual drift, a change at x = 0)
the ties below decide.

How the remaining ambiguities are resolved, by what a wrong choice costs (measured on the tuning suite):
- "gain" wins where G only scales (parsimony: 1 number). Its two explanations ask for opposite
  corrections (an actuator gain: keep x = C^-1 y and re-learn B; a sensor gain: rescale the estimate),
  so the controller keeps its model and reports the diagnosis: adapting B under a sensor gain made the
  loop track y more precisely and x worse (harm 1.11 on sensor-gain-075), adapting C under an actuator
  gain rescales the estimate (harm 2 to 3); keeping the model gives the nominal's behaviour in both.
- C starts `c_prior` = 8 nats behind (posterior odds of e^8 needed): a wrong C rescales the state
  estimate, a wrong A or B where the sensor changed behaves like the nominal model. The onset of an
  abrupt sensor change pays it easily; 0 and 3 nats raised false sensor alarms on the tuning part.
- A switch to a sensor hypothesis (C, B+C) needs one decisive piece of evidence (`decide`,
  `sensor_onset` = 8 nats): the window after the event alone, or the onset alone, must put it that far
  ahead of the best hypothesis that keeps the sensor. After a change that is a sensor change in output
  space (an eigenvalue-keeping A change is one channel's gain), small leads of both kinds added up to a
  wrong C (docs/reorganisation.md has the numbers).
- Between nested families that fit equally, the smaller wins by its smaller penalty (parsimony).

Scores: each hypothesis is fitted by least squares (C by Gauss-Newton) and scored by its Gaussian
log-likelihood with the fitted residual covariance minus k/2 log n (BIC: the Laplace approximation of
the log marginal likelihood), plus its log prior (0, or -c_prior for C). `posterior()` normalises
exp(score): the number that goes into every step record. The winner changes to a hypothesis that beats
it by `margin` nats and every rival by `separation` (x4 before `min_steps` samples); the bank closes
`window` steps after the last surprise event. The fits only choose which blocks adapt; the adaptation is
the rate-limited gradient step of `adaptation.adapt_step`.

Every fit above is linear least squares in w = (y0, u, y1) (C: Gauss-Newton, whose Jacobian is linear
in w too), so it needs only the window's sufficient statistics n and M = sum w w^T (5 x 5): the bank
keeps M recursively (one outer product in, one out as the window slides; rebuilt from the samples
every `max_samples` slides so rounding cannot accumulate), and a refit costs the same at 300 samples
as at 10. The scores equal the stacked-sample fits up to rounding (1e-12 nats), far below the margins.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ._fastnp import ul as _ul
from .models.base import LOG2PI, LatentModel

#: what a (re)start replaces: the window and what it was fitted against (a shelved window keeps these)
_WINDOW_STATE = ("_A0", "_B0", "_C0", "_A0C0i", "_rho0", "anchor", "_buf", "_M", "_slides", "_last_y", "_pre", "_q",
                 "_c_est", "_theta", "_family_scores", "_jump_g", "_backoff", "sensor_family", "_scores",
                 "_scores0", "_k", "_job", "_post")

def _sample(y0: np.ndarray, u: float, y1: np.ndarray) -> np.ndarray:
    """One window sample w = (y0, u, y1)."""
    w = np.empty(5)
    w[:2] = y0
    w[2] = u
    w[3:] = y1
    return w


def _slide_in(buf: deque, M: np.ndarray, slides: int, w: np.ndarray, max_samples: int) -> tuple[np.ndarray, int]:
    """Append w to a window (its samples `buf`, M = sum w w^T in place) and drop the oldest beyond
    `max_samples`; M is rebuilt from the samples every `max_samples` slides so rounding cannot accumulate.
    Returns (M, slides), M a new array when rebuilt."""
    buf.append(w)
    M += np.outer(w, w)
    if len(buf) > max_samples:
        old = buf.popleft()
        slides += 1
        if slides >= max_samples:
            W = np.array(buf)
            return W.T @ W, 0
        M -= np.outer(old, old)
    return M, slides


#: hypothesis -> the model blocks it adapts
HYPOTHESIS_BLOCKS: dict[str, tuple[str, ...]] = {
    "none": (), "gain": (), "B": ("B",), "A": ("A",), "C": ("C",), "A+B": ("A", "B"), "B+C": ("B", "C"),
}
#: free numbers of each output-space family (the BIC penalty is k/2 log n)
HYPOTHESIS_DOF: dict[str, int] = {"none": 0, "gain": 1, "B": 2, "A": 4, "C": 4, "A+B": 6, "B+C": 3}
#: the sensor hypothesis' sub-families -> their free numbers (C is their mixture)
SENSOR_FAMILIES: dict[str, int] = {"full": 4, "uniform": 1, "channel1": 1, "channel2": 1}
#: the one-number sensor sub-families -> the output rows (of C0) their gain scales
GAIN_ROWS: dict[str, tuple[int, ...]] = {"uniform": (0, 1), "channel1": (0,), "channel2": (1,)}


@dataclass(frozen=True)
class HypothesisConfig:
    """Competing structural explanations of a surprise, compared by windowed BIC."""

    hypotheses: tuple[str, ...] = ("none", "gain", "B", "A", "C", "B+C")
    stability_slack: float = 0.005  # `block_target`: spectral radius the gradient may add over fit and event
    c_prior: float = 8.0          # nats the sensor hypothesis starts behind (module doc)
    sensor_onset: float = 8.0     # nats the window or the onset alone must add to a sensor lead (`decide`)
    margin: float = 2.0           # nats a hypothesis must gain over the current winner (Bayes factor e^2) ...
    separation: float = 2.0       # ... and over every rival hypothesis (else: ambiguous, keep the winner)
    window: int = 200             # the bank stays open this many steps after the last surprise event
    min_steps: int = 30           # samples before a decision at the plain margin ...
    early_steps: int = 10         # ... before that, from this many on, at 4 x the margin
    early_rivals: float = 2.0     # ... and early_rivals x the separation (`decide`)
    restart_surprise: float = 25.0  # a normalised surprise this large restarts an open bank
    max_samples: int = 300        # the fit uses at most the latest this many samples
    every: int = 5                # refit every this many steps
    gn_iters: int = 3             # Gauss-Newton iterations at the first fit of a sensor sub-family ...
    warm_iters: int = 1           # ... and at each later refit (warm-started from the last one)
    onset_steps: int = 8          # samples before the event kept for the change point (0: no onset term)
    backoff_evidence: float = 3.0  # nats the onset must add to a sensor gain (`sensor_backoff`; 0: off)
    restart_held: bool = True     # a new event after a decision has held restarts the window (`holding`) ...
    shelf_steps: int = 40         # ... on trial: the old window comes back if no switch came in this many steps
    fresh_calm: int = 10          # a new event after this many calm steps restarts an undecided window on
    #                               trial (`Controller._fresh_event`; 0: off)
    hedge_nats: float = 3.0       # a one-channel gain loss this close to the best explanation is hedged (`hedge`; <0: off)
    # the sub-families of the sensor hypothesis: a general C, a uniform gain, one channel's gain
    sensor_families: tuple[str, ...] = ("full", "uniform", "channel1", "channel2")

    def __post_init__(self) -> None:
        unknown = [h for h in self.hypotheses if h not in HYPOTHESIS_BLOCKS]
        if unknown or "none" not in self.hypotheses:
            raise ValueError(f"hypotheses must include 'none' and come from {list(HYPOTHESIS_BLOCKS)}, "
                             f"got {list(self.hypotheses)}")
        if self.fresh_calm < 0:
            raise ValueError(f"fresh_calm must be >= 0, got {self.fresh_calm}")
        if self.margin < 0 or self.separation < 0 or self.c_prior < 0 or self.sensor_onset < 0:
            raise ValueError(f"margin, separation, c_prior and sensor_onset must be >= 0, got {self.margin}, "
                             f"{self.separation}, {self.c_prior}, {self.sensor_onset}")
        bad = [f for f in self.sensor_families if f not in SENSOR_FAMILIES]
        if bad or not self.sensor_families:
            raise ValueError(f"sensor_families must be a non-empty subset of {list(SENSOR_FAMILIES)}, "
                             f"got {list(self.sensor_families)}")
        if self.onset_steps < 0:
            raise ValueError(f"onset_steps must be >= 0, got {self.onset_steps}")
        if self.backoff_evidence < 0:
            raise ValueError(f"backoff_evidence must be >= 0, got {self.backoff_evidence}")
        if self.early_rivals < 1.0:
            raise ValueError(f"early_rivals must be >= 1, got {self.early_rivals}")
        if not 1 <= self.early_steps <= self.min_steps <= self.max_samples:
            raise ValueError(f"need 1 <= early_steps <= min_steps <= max_samples, got {self.early_steps}, "
                             f"{self.min_steps}, {self.max_samples}")


def gaussian_loglik(res: np.ndarray) -> float:
    """Max log-likelihood of residuals (n, p) under N(0, S) with S their ML covariance."""
    n, p = res.shape
    S = res.T @ res / n + 1e-12 * np.eye(p)
    return -0.5 * n * (float(np.linalg.slogdet(S)[1]) + p * (1.0 + LOG2PI))


_RIDGE2 = 1e-12 * np.eye(2)     # the ridge the 2 x 2 residual covariances get (one constant, read-only)
_RIDGE2.setflags(write=False)


def _per_sample(W: np.ndarray, x: np.ndarray) -> np.ndarray:
    """W_h x_i for W (H, a, b) and x (n, b): (H, n, a), == einsum("hab,ib->hia") entry for entry. einsum
    writes the a-by-n layout 4x faster (18 -> 4 us at H = 30, n = 9) with the same products and sums
    (the same numbers in every one of 2000 random cases); the result is its transposed view."""
    return np.einsum("hab,ib->hai", W, x).transpose(0, 2, 1)


@lru_cache(maxsize=32)
def _gain_rows(pairs: tuple[tuple[str, bool], ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For one-number sensor families (family, G free): which rows of C0 each gain scales (K, 2), which
    have G free (K,), and both twice (a point and its forward difference), read-only."""
    rows = np.array([[1.0 if i in GAIN_ROWS[f] else 0.0 for i in range(2)] for f, _ in pairs])
    free = np.array([g for _, g in pairs])
    out = (rows, free, np.vstack([rows, rows]), np.concatenate([free, free]))
    for a in out:
        a.setflags(write=False)
    return out


def _prefix_suffix(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a, b (H, n): P (H, n+1) with P[:, j] = sum of a[:, :j], and S (H, n+1) with S[:, j] = sum of
    b[:, j:] (S[:, n] = 0), each summed in order by one cumsum written in place (the same sums as a cumsum
    concatenated with a column of zeros)."""
    H, n = a.shape
    P = np.zeros((H, n + 1))
    np.cumsum(a, axis=1, out=P[:, 1:])
    S = np.zeros((H, n + 1))
    np.cumsum(b[:, ::-1], axis=1, out=S[:, n - 1::-1])
    return P, S


@lru_cache(maxsize=32)
def _repeated(pairs: tuple[tuple[str, bool], ...], m: int) -> tuple[np.ndarray, np.ndarray]:
    """`_gain_rows`' rows (K, 2) and free (K,), each repeated m times in place (read-only)."""
    rows, free, _, _ = _gain_rows(pairs)
    out = (np.repeat(rows, m, axis=0), np.repeat(free, m))
    for a in out:
        a.setflags(write=False)
    return out


@lru_cache(maxsize=32)
def _diag_places(H: int, L: int, diag: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For `_ell`'s rows h reading column h % diag: the rows hs with a change point in sight, their change
    points j = h % diag - 1 and j + 1, and the mask (H, L+1, 1) of the samples before each row's j."""
    col = np.arange(H) % diag
    hs = np.flatnonzero(col)
    j = col[hs] - 1
    j1 = j + 1
    before = (np.arange(L + 1)[None, :] < col[:, None] - 1)[:, :, None]
    for a in (hs, j, j1, before):
        a.setflags(write=False)
    return hs, j, j1, before


@lru_cache(maxsize=8)
def _steps(d: int, h: float) -> np.ndarray:
    """The point and its d forward-difference points, as offsets (d + 1, d): [0; h I] (read-only)."""
    out = np.vstack([np.zeros(d), np.eye(d)]) * h
    out.setflags(write=False)
    return out


def _loglik_rss2(R: np.ndarray, n: int) -> np.ndarray:
    """`gaussian_loglik` of 2-D residuals from their sums of outer products R = res^T res (H, 2, 2)."""
    S = R / n + _RIDGE2
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    bad = ~(det > 0)
    if bad.any():   # not positive definite by rounding: the general log-determinant
        det[bad] = np.exp(np.linalg.slogdet(S[bad])[1])
    return -0.5 * n * (np.log(det) + 2 * (1.0 + LOG2PI))


def _logsumexp(a: np.ndarray) -> np.ndarray:
    """log sum exp over the last axis of a (H, K) array: (H,)."""
    m = a.max(axis=1)
    return m + np.log(np.exp(a - m[:, None]).sum(axis=1))


def _spectral_radius(A: np.ndarray) -> float:
    """max |eigenvalue| (closed form for 2 x 2: the roots of l^2 - tr l + det)."""
    if A.shape == (2, 2):
        tr, det = float(A[0, 0] + A[1, 1]), float(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])
        disc = 0.25 * tr * tr - det
        if disc >= 0.0:
            r = disc ** 0.5
            return max(abs(0.5 * tr + r), abs(0.5 * tr - r))
        return abs(det) ** 0.5        # complex pair: |l|^2 = det
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _profiled_g(F: np.ndarray, S0u: np.ndarray, S1u: np.ndarray, Suu: float) -> np.ndarray:
    """The least-squares G (k, 2) given F (k, 2, 2): (sum u y1 - F sum u y0) / sum u^2."""
    return (S1u[None, :] - F @ S0u) / Suu


def _w(F: np.ndarray, G: np.ndarray) -> np.ndarray:
    W = np.empty((2, 3))
    W[:, :2] = F
    W[:, 2] = G
    return W


def _lsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares of the normal equations A x = b (A symmetric PSD, b a vector or a matrix): a direct
    solve; the minimum-norm lstsq where that fails (A singular)."""
    if _ul is not None:
        with np.errstate(all="ignore"):
            x = (_ul.solve1 if b.ndim == 1 else _ul.solve)(A, b, signature="dd->d")
        if np.isfinite(x).all():
            return x
    return np.linalg.lstsq(A, b, rcond=None)[0]


class WindowStats(NamedTuple):
    """Sufficient statistics of samples w_i = (y0_i (2), u_i, y1_i (2)): M = sum w w^T (5 x 5) and n."""

    M: np.ndarray
    n: int

    @staticmethod
    def of(y0: np.ndarray, u: np.ndarray, y1: np.ndarray) -> WindowStats:
        W = np.column_stack([y0, u, y1])
        return WindowStats(W.T @ W, len(u))


class _GainBatch(NamedTuple):
    """A batch of one-number sensor sub-families (`HypothesisBank._gain_batch`)."""

    pairs: tuple[tuple[str, bool], ...]   # (family, G free)
    rows: np.ndarray                # (K, 2): which rows of C0 each gain scales
    free: np.ndarray                # (K,): G free (B+C) or G = C B0 (C)
    sensors: Callable[[np.ndarray, np.ndarray], np.ndarray]   # (th (m,), rows (m, 2)) -> C (m, 2, 2)
    wof: Callable[[np.ndarray, np.ndarray], np.ndarray]       # (C (m, 2, 2), free (m,)) -> [F | G] (m, 2, 3)
    rows2: np.ndarray               # rows and free twice (a point and its forward difference, `_gain_jac`)
    free2: np.ndarray


class HypothesisBank:
    """Which part of the model should reorganise? Decided by data, in output coordinates (module doc)."""

    def __init__(self, cfg: HypothesisConfig):
        self.cfg = cfg
        self.winner = "none"
        self.open = False
        self.opened_at: list[int] = []
        self.anchor: np.ndarray | None = None
        self._scores: dict[str, float] = {}
        # the same fit's scores without the onset term (`_fit_parts`): what the window after the event says
        self._scores0: dict[str, float] = {}
        self._buf: deque[np.ndarray] = deque()   # the window's samples w = (y0, u, y1)
        self._M = np.zeros((5, 5))               # sum of w w^T over the window
        self._slides = 0                         # samples dropped since M was last rebuilt from _buf
        self._post: tuple[dict[str, float], dict[str, float]] | None = None   # (scores, their posterior)
        self._post_trial: tuple[bool, str] = (False, "none")   # (on trial, winner) the posterior was named for
        self._last_y: np.ndarray | None = None
        self._c_est: np.ndarray | None = None
        self._theta: dict[str, np.ndarray] = {}        # each sensor sub-family's last fit (warm start)
        self._family_scores: dict[str, float] = {}
        # the one-number sensor families' gain at their most likely change point (`_gain_scores`), and
        # (that gain, what the onset adds to the family over the best sensor-keeping hypothesis) from the
        # latest fit (`sensor_backoff`)
        self._jump_g: dict[tuple[str, bool], float | None] = {}
        self._backoff: dict[str, tuple[float | None, float]] = {}
        # the one-channel gain losses the data could not rule out (`hedge`): output row -> (g, the sensor
        # C0 of the window that fitted g); kept across windows and after the bank closes
        self._hedge: dict[int, tuple[float, np.ndarray]] = {}
        # per-window memos of `_onset_samples`, `_event_map` and `_old_residuals`, keyed by the arrays they
        # are made from
        self._onset_c: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._event_c: tuple[np.ndarray, ...] | None = None
        self._r_old_c: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # a refit in progress: its parts and the window size it was taken at (`_fit_parts`)
        self._job: tuple[Generator[None, None, dict[str, float]], int] | None = None
        self._k = 0
        # a restart on trial (`start`): (its step, the winner then, the old window's state)
        self._shelf: tuple[int, str, dict] | None = None
        # a working decision holds (`decide`): the last step the controller was surprised (none yet: later
        # than any step, so no hold)
        self._surprised_at = 10**9
        self._hold = False
        # the best-scoring sub-family of each sensor hypothesis at the latest fit ("full", "uniform",
        # "channel1", "channel2"): the controller adapts C within it (`Controller._structure`)
        self.sensor_family: dict[str, str] = {}
        self._A0 = self._C0 = np.eye(2)
        self._B0 = np.zeros(2)
        self._A0C0i = np.eye(2)
        self._rho0 = 1.0
        # the onset: the latest samples seen while closed or open (consecutive steps only), the ones
        # from before the event that opened the bank, and the event's own first sample
        self._recent: deque[np.ndarray] = deque(maxlen=cfg.onset_steps)
        self._seen: tuple[int, np.ndarray] | None = None
        self._pre = np.zeros((0, 5))
        self._q: np.ndarray | None = None

    def reset(self) -> None:
        """Close and forget: the controller returned to its starting model."""
        self._shelf = None
        self.open = False
        self.winner = "none"
        self._clear()
        self._scores = {}

    def active(self) -> tuple[str, ...]:
        return HYPOTHESIS_BLOCKS[self.winner]

    def target(self) -> np.ndarray | None:
        """Where the blocks outside the winner go: back to the model at the event while the bank is
        open (so an early wrong guess is undone); once it closes they hold."""
        return self.anchor if self.open else None

    def block_target(self, dA_now: np.ndarray) -> np.ndarray | None:
        """A guard on the A block while "A" wins and the bank is open: where the recursive gradient has
        taken the A block (dA_now, its change since the event) to a model whose slowest mode is slower
        than both the model at the event and the window's batch fit allow (spectral radius above both
        by `stability_slack`), the change dA = C0^-1 F C0 - A0 of the window's least-squares F (G = G0)
        in model coordinates, for the A block to move toward; None otherwise.

        The gradient of `adapt_step` sees the window one sample at a time through an information matrix
        smoothed over ~20 steps; right after a decision it can leave the slow modes ill-determined and
        step through an unstable model (tuning/dynamics-similarity-450 seed 8: spectral radius 1.02 for
        40 steps, u saturated, x2 past its bound), while the batch fit of the same samples is within 0.01
        of the change. The guard leaves every other case to the gradient: pulling towards the batch fit
        always (tried) lags a gradual drift, whose window mixes the old dynamics with the new (gradual:
        cf x1 RMSE 0.036 -> 0.072, seeds 0, 1, 4, 8). It holds from the first decision on (early_steps
        samples: a decision before min_steps needs 4 x the margin): seed 7 of the same case decided A at
        20 samples and its gradient reached spectral radius 1.019 five steps later, before min_steps."""
        if not self.open or self.winner != "A" or len(self._buf) < self.cfg.early_steps:
            return None
        slack = self.cfg.stability_slack
        r_now = _spectral_radius(self._A0 + dA_now)
        if r_now <= self._rho0 + slack:      # the cheap half of the test first (most steps end here)
            return None
        M = self._M
        S00 = M[:2, :2]
        if np.linalg.cond(S00) > 1e8:
            return None
        # the "A" hypothesis' fit of `_fit_parts` on the window now, written as F = (...) S00^-1 (sharing
        # `_fit_parts`' solve moves its last bits, which the loop carries to the 4th decimal of the suite)
        G0 = self._C0 @ self._B0
        F = (M[3:5, :2] - np.outer(G0, M[2, :2])) @ np.linalg.inv(S00)
        dA = np.linalg.inv(self._C0) @ F @ self._C0 - self._A0
        return dA if r_now > _spectral_radius(self._A0 + dA) + slack else None

    @property
    def holding(self) -> bool:
        """Open, with a decision that adapts blocks and has predicted without surprise for more than
        `min_steps` steps since (as of the last sample): the decision holds (`decide`)."""
        return self.cfg.restart_held and self.open and self._hold

    def start(self, model: LatentModel, y_prev: np.ndarray | None, t: int, trial: bool = False) -> None:
        """Open (or restart) on a surprise event, against the model as it stands now. `trial` (a restart
        while a decision holds): the old window is shelved, kept up to date, and comes back if the new one
        has not switched the winner within `shelf_steps` steps (`_shelve_push`)."""
        self._shelf = None
        if trial and self.open:
            old = {k: getattr(self, k) for k in _WINDOW_STATE}
            old["_job"] = None
            old["_buf"] = deque(self._buf)
            old["_M"] = self._M.copy()
            self._shelf = (t, self.winner, old)
        A, B, C = model.structural_matrices()
        self._A0, self._B0, self._C0 = A.copy(), B[:, 0].copy(), C.copy()
        self._A0C0i = self._A0 @ np.linalg.inv(self._C0)     # the transition map's F part (`_wt`)
        self._rho0 = _spectral_radius(self._A0)
        self.anchor = model.get_params().copy()
        self._clear()
        self._last_y = None if y_prev is None else y_prev.copy()
        self._pre = np.array(self._recent) if self._recent else np.zeros((0, 5))
        self._q = None
        self._c_est = self._C0.copy()
        self._theta = {}
        self._family_scores = {}
        self._jump_g = {}
        self._backoff = {}
        self.sensor_family = {}
        self._scores = {}
        self._k = 0
        if not self.open:
            self.winner = "none"     # a new event: the winner is relative to the model as it stands
        self.open = True
        self.opened_at.append(t)

    def _clear(self) -> None:
        self._job = None
        self._buf = deque()
        self._M = np.zeros((5, 5))
        self._slides = 0

    def _shelve_push(self, y: np.ndarray, u_prev: float, t: int) -> bool:
        """The shelved window takes the sample too; it comes back once the trial window has had
        `shelf_steps` steps without switching the winner (True: it is back, with this sample), and is
        dropped when the trial window switches."""
        assert self._shelf is not None
        t0, winner0, old = self._shelf
        if self.winner != winner0:
            self._shelf = None
            return False
        ly = old["_last_y"]
        if ly is not None:
            old["_M"], old["_slides"] = _slide_in(old["_buf"], old["_M"], old["_slides"], _sample(ly, u_prev, y),
                                                  self.cfg.max_samples)
            old["_k"] += 1
        old["_last_y"] = y.copy()
        if t - t0 >= self.cfg.shelf_steps:
            for k, v in old.items():
                setattr(self, k, v)
            self._shelf = None
            return True
        return False

    def _push(self, y0: np.ndarray, u: float, y1: np.ndarray) -> bool:
        """Add a sample to the window (False: it was the event's own, kept for the onset)."""
        w = _sample(y0, u, y1)
        if self._q is None and len(self._pre):
            self._q = w     # the event's own sample: it may straddle the change, so it is scored apart
            return False
        self._M, self._slides = _slide_in(self._buf, self._M, self._slides, w, self.cfg.max_samples)
        return True

    def window(self) -> WindowStats:
        """The sufficient statistics of the samples in the window now."""
        return WindowStats(self._M.copy(), len(self._buf))

    def _remember(self, y: np.ndarray, u_prev: float, t: int) -> None:
        """Keep the latest `onset_steps` consecutive samples, whether the bank is open or not."""
        if self.cfg.onset_steps:
            seen = self._seen
            if seen is not None and seen[0] == t - 1:
                self._recent.append(_sample(seen[1], u_prev, y))
            elif seen is not None:
                self._recent.clear()
            self._seen = (t, y.copy())

    def observe(self, y: np.ndarray, u_prev: float, t: int, t_event: int, surprised: bool = True) -> str:
        """One sample; `surprised`: the controller's smoothed surprise is above its event threshold now
        (the decision rule holds a working decision, `decide`)."""
        self._remember(y, u_prev, t)
        if surprised:
            self._surprised_at = t
        self._hold = t - self._surprised_at > self.cfg.min_steps and bool(HYPOTHESIS_BLOCKS[self.winner])
        return self._observe(y, u_prev, t, t_event)

    def _observe(self, y: np.ndarray, u_prev: float, t: int, t_event: int) -> str:
        if not self.open:
            return self.winner
        if t - t_event > self.cfg.window:
            self.open = False
            self._shelf = None
            self._clear()
            return self.winner
        back = self._shelf is not None and self._shelve_push(y, u_prev, t)
        if not back and self._last_y is not None and self._push(self._last_y, u_prev, y):
            self._k += 1            # samples into the window (the refit schedule)
        self._last_y = y.copy()
        n = len(self._buf)
        if self._job is None and n >= self.cfg.early_steps and self._k % self.cfg.every == 0:
            if self.winner == "none":
                # until the first decision after an event (the urgent one): at once
                self._scores = self.fit(self.window())
                self.winner = self.decide(self._scores, self.winner, n, self._scores0)
                return self.winner
            self._job = (self._fit_parts(self.window()), n)
        if self._job is not None:
            job, n_fit = self._job
            try:
                next(job)
            except StopIteration as done:
                self._job = None
                if done.value:
                    self._scores = done.value
                    self.winner = self.decide(self._scores, self.winner, n_fit, self._scores0)
        return self.winner

    def decide(self, sc: dict[str, float], current: str, n: int,
               sc0: dict[str, float] | None = None) -> str:
        """Switch to the best-scoring hypothesis when it beats the current winner by `margin` and every
        other rival by `separation` (before `min_steps` samples: 4 x the margin, `early_rivals` x the
        separation; rivals that adapt a superset of its blocks do not count); else keep the current one.
        With `sc0` (the same fit without the onset term), a switch to a sensor hypothesis is a candidate only where the onset carries it
        (`_sensor_carried`)."""
        if sc0 is not None and not self._sensor_carried(sc, sc0):
            sc = {k: v for k, v in sc.items() if k == current or "C" not in HYPOTHESIS_BLOCKS[k]}
        best = max(sc, key=lambda k: sc[k])
        # in a window on trial (`start`) the model as it stands, the current decision's blocks adapted, is
        # the window's "none": a switch must beat that, and only a hypothesis that adapts blocks is one
        trial = self._shelf is not None
        cur = "none" if trial or current not in sc else current
        need = 1.0 if n >= self.cfg.min_steps else 4.0
        if best == cur or sc[best] <= sc[cur] + need * self.cfg.margin or (trial and not HYPOTHESIS_BLOCKS[best]):
            return current
        # a decision that adapts blocks holds once the model it made has predicted without surprise for
        # `min_steps` steps: after the change, hypotheses equivalent in output space (an eigenvalue-keeping
        # A change and a C change) trade places by a few nats as the window slides (the plant's tanh bend
        # absorbed by one family's free numbers more than the other's), and each switch re-learns another
        # block. A switch that only adds blocks (A -> A+B) is a refinement and is not held, nor is a return
        # to a hypothesis that adapts nothing (none, gain: keeping the model is the do-no-harm direction)
        if (self._hold and HYPOTHESIS_BLOCKS[best]
                and not set(HYPOTHESIS_BLOCKS[best]) >= set(HYPOTHESIS_BLOCKS[cur])):
            return current
        # a rival that adapts a superset of best's blocks (B+C against C, B against gain) is not another
        # explanation but the same one with more free numbers: BIC has weighed it already
        mine = set(HYPOTHESIS_BLOCKS[best])
        rivals = [v for k, v in sc.items()
                  if k not in (best, cur, "none") and not mine < set(HYPOTHESIS_BLOCKS[k])]
        # before min_steps the winner needs 4 margins over the current one (few samples: a change is
        # easily seen where there is none) but fewer separations over its rivals: both are already far
        # ahead of the current model, and the question is only which one. At 4 separations a rival 7.5
        # nats behind after 15-25 samples (tuning/actuator-routing-flip-x2: A behind B, both 27-52 nats
        # ahead of none) held the decision to the 30th sample, 20 steps in which the wrong-signed plan
        # drove x2 past its bound
        sep = min(need, self.cfg.early_rivals) * self.cfg.separation
        if rivals and sc[best] <= max(rivals) + sep:
            return current
        return best

    def _sensor_carried(self, sc: dict[str, float], sc0: dict[str, float]) -> bool:
        """Is the best sensor hypothesis' lead over the best hypothesis that keeps the sensor carried by one
        piece of evidence alone: the window after the event (`sc0`, its lead there) or the onset (what the
        onset term adds to the lead), each `sensor_onset` nats on top of c_prior? After the change a sensor
        change and an A or B change can be the same output-space model (module doc); there the window's
        scores differ by parsimony and by how each family's free numbers absorb the plant's nonlinearity,
        and the onset of a change at a zero crossing is weak: small leads of both kinds add up to a
        decision that is wrong (a dynamics change that keeps the eigenvalues taken for one channel's
        gain). A wrong sensor rescales the state estimate, a wrong A or B keeps it."""
        sens = [k for k in sc if "C" in HYPOTHESIS_BLOCKS[k]]
        rest = [k for k in sc if "C" not in HYPOTHESIS_BLOCKS[k]]
        if not sens or not rest or not sc0:
            return True
        s = max(sens, key=lambda k: sc[k])
        r = max(rest, key=lambda k: sc[k])
        window = sc0[s] - sc0[r]
        onset = (sc[s] - sc[r]) - window
        return max(window, onset) >= self.cfg.sensor_onset

    def fit(self, y0: np.ndarray | WindowStats, u: np.ndarray | None = None,
            y1: np.ndarray | None = None) -> dict[str, float]:
        """Score (nats: log-likelihood - BIC penalty + log prior) of each hypothesis on y1 ~ F y0 + G u,
        from the samples (y0 (n, 2), u (n,), y1 (n, 2)) or from their `WindowStats`."""
        st = y0 if isinstance(y0, WindowStats) else WindowStats.of(y0, u, y1)  # type: ignore[arg-type]
        job = self._fit_parts(st)
        while True:
            try:
                next(job)
            except StopIteration as done:
                return done.value

    def _fit_parts(self, st: WindowStats) -> Generator[None, None, dict[str, float]]:
        """`fit` in four parts (the other hypotheses, the general sensor, the one-number sensor families of
        C, those of B+C), yielding between them: once the bank has decided something, `observe` runs one
        part a step, so a refit's cost is spread over the steps before the next one (its decision lands
        three steps after the window it is taken on; until the first decision, the urgent one, refits run
        at once). Everything it reads is fixed at its first part."""
        M, n = st.M, st.n
        Sxx, Sx1, S11 = M[:3, :3], M[:3, 3:], M[3:, 3:]     # x = (y0, u): regressors; y1: targets
        S0u, S1u, Suu = M[:2, 2], M[3:, 2], float(M[2, 2])
        F0, G0, W0 = self._event_map()
        hyps = self.cfg.hypotheses
        W: dict[str, np.ndarray] = {"none": W0}     # each hypothesis' fitted [F | G] (2 x 3)
        if "gain" in hyps or "B" in hyps:
            uZ = S1u - F0 @ S0u                        # sum u (y1 - F0 y0)
            if "gain" in hyps:
                W["gain"] = _w(F0, float(G0 @ uZ / max(Suu * float(G0 @ G0), 1e-12)) * G0)
            if "B" in hyps:
                W["B"] = _w(F0, uZ / max(Suu, 1e-12))
        if "A" in hyps:
            # least squares of y1 - G0 u on y0: S00 F^T = sum y0 (y1 - G0 u)^T
            W["A"] = _w(_lsq(Sxx[:2, :2], Sx1[:2] - np.outer(S0u, G0)).T, G0)
        if "A+B" in hyps:
            W["A+B"] = _lsq(Sxx, Sx1).T
        names = list(W)
        Ws = np.array([W[k] for k in names])                     # (H, 2, 3)
        R = self._rss(Ws, Sxx, Sx1, S11)
        ll = ll0 = _loglik_rss2(R, n)
        onset = len(self._pre) > 0 and self._q is not None and st.n == len(self._buf)
        if onset:   # the change point, marginalised: a uniform prior over its L + 2 places
            X = self._onset_samples()
            ell = self._ell(X, W0, Ws, Ws, R / n, r_old=self._old_residuals(X, W0))
            ll = ll + _logsumexp(ell) - np.log(ell.shape[1])
        log_n = np.log(n)
        out = {k: v - HYPOTHESIS_DOF[k] * 0.5 * log_n for k, v in zip(names, ll.tolist())}
        out0 = {k: v - HYPOTHESIS_DOF[k] * 0.5 * log_n for k, v in zip(names, ll0.tolist())}
        theta = self._theta
        if "C" in hyps or "B+C" in hyps:
            # the sensor hypotheses are mixtures of sub-families (uniform prior over them): for C a general
            # C, a uniform gain C = g C0, one channel's gain (row i of C0 times g), with G = C B0; for B+C
            # a uniform or one-channel gain with G free (an actuator change at the same time); each scored
            # by its own BIC, with the onset marginalised per change point
            ctx = (X if onset else None, W["none"], Sxx, Sx1, S11, n)
            gains = tuple(f for f in self.cfg.sensor_families if f != "full")
            fam_sc: dict[tuple[str, bool], float] = {}
            fam_sc0: dict[tuple[str, bool], float] = {}     # the same without the onset term
            # the one-number families' window fits (Gauss-Newton) in this first part, their scores (jump
            # steps, onset) in the last two: the parts cost about the same (the numbers do not move)
            batches = []
            for hyp, free_g in (("C", False), ("B+C", True)):
                pairs = [(f, free_g) for f in gains if hyp in hyps]
                if pairs:
                    gb = self._gain_batch(pairs, Sxx, Sx1)
                    batches.append((gb, self._gain_fit(gb, Sxx, Sx1)))
            if "full" in self.cfg.sensor_families and "C" in hyps:
                yield
                fam_sc[("full", False)], fam_sc0[("full", False)] = self._sensor_score("full", False, *ctx)
            for gb, th in batches:
                yield
                g1, g0 = self._gain_scores(gb, th, *ctx)
                fam_sc.update(zip(gb.pairs, g1.tolist()))
                fam_sc0.update(zip(gb.pairs, g0.tolist()))
            if self._theta is not theta:    # the bank restarted meanwhile: these fits are stale
                return {}
            # each hypothesis' mixture over its families, both hypotheses and with / without the onset in
            # one pass (rows padded with -inf: exp gives +0.0, which leaves each row's sum as it was)
            mixed = [(hyp, [f for f in self.cfg.sensor_families if (f, free_g) in fam_sc], free_g)
                     for hyp, free_g in (("C", False), ("B+C", True)) if hyp in hyps]
            mixed = [(hyp, fams, free_g) for hyp, fams, free_g in mixed if fams]
            if mixed:
                width = max(len(fams) for _, fams, _ in mixed)
                grid = np.full((2 * len(mixed), width), -np.inf)
                for i, (_, fams, free_g) in enumerate(mixed):
                    grid[2 * i, :len(fams)] = [fam_sc[(f, free_g)] for f in fams]
                    grid[2 * i + 1, :len(fams)] = [fam_sc0[(f, free_g)] for f in fams]
                lse = _logsumexp(grid).tolist()
                for i, (hyp, fams, _) in enumerate(mixed):
                    sc = grid[2 * i, :len(fams)]
                    self.sensor_family[hyp] = fams[int(np.argmax(sc))]
                    if hyp == "C":
                        self._family_scores = dict(zip(fams, sc.tolist()))
                    out[hyp] = float(lse[2 * i] - np.log(len(fams))) - self.cfg.c_prior
                    out0[hyp] = float(lse[2 * i + 1] - np.log(len(fams))) - self.cfg.c_prior
        self._scores0 = out0
        if onset and "C" in hyps and fam_sc:
            # what the onset adds to each one-number sensor family over what it adds to the best hypothesis
            # that keeps the sensor (`sensor_backoff`)
            rest = [k for k in out if "C" not in HYPOTHESIS_BLOCKS[k]]
            r = max(rest, key=lambda k: out[k])
            lead = out[r] - out0[r]
            self._backoff = {f: (self._jump_g.get((f, False)), fam_sc[(f, False)] - fam_sc0[(f, False)] - lead)
                             for f in GAIN_ROWS if (f, False) in fam_sc}
        if self.cfg.hedge_nats >= 0 and fam_sc:
            self._set_hedge(out, fam_sc)
        return out

    def _set_hedge(self, out: dict[str, float], fam_sc: dict[tuple[str, bool], float]) -> None:
        """Where the best sensor-keeping hypothesis changes A, record each one-channel gain loss (channel1,
        channel2 with g < 1) whose own score, without the sensor prior, is within `hedge_nats` of it and
        ahead of `none` by the margin (`hedge`)."""
        rest = {k: v for k, v in out.items() if "C" not in HYPOTHESIS_BLOCKS[k]}
        top = max(rest, key=lambda k: rest[k])
        if "A" not in HYPOTHESIS_BLOCKS[top]:     # the rival explanation is a dynamics change (F moves)
            return
        best, none = rest[top], out["none"]
        for fam in ("channel1", "channel2"):
            s, th = fam_sc.get((fam, False)), self._theta.get(fam)
            if s is None or th is None:
                continue
            g = float(th[0])
            if 0.0 < g < 1.0 and s >= best - self.cfg.hedge_nats and s >= none + self.cfg.margin:
                self._hedge[GAIN_ROWS[fam][0]] = (g, self._C0)   # (start() replaces C0, never writes it)

    def hedge(self) -> list[tuple[int, float, np.ndarray]]:
        """The one-channel sensor gain losses that the data could not rule out: [(output row i, g, C_ref)],
        row i reading g times what it read through C_ref (the sensor of the window that fitted g).

        A gain g on one channel, C = D C0 with D = diag(g, 1) or diag(1, g), moves the output-space
        transition to D F0 D^-1 and the input map to D G0. An A change by the similarity D (the same
        eigenvalues) gives the same F and keeps G0; in closed loop, on this plant, G is not identified well
        enough to tell them apart (the window's least-squares G reads 1.5-3 x the model's G0 on its first
        entry with no shift at all: the loop's feedback and the plant's tanh bend), and a change at a zero
        crossing of that channel leaves no jump for the onset to see. The window's F pins g (tuning
        sensor-channel1-060-early: g = 0.60-0.61 from 45 samples on, for a true 0.60), so the question left
        is only which of the two it is. The bank's decision keeps the model's scale (A: the do-no-harm
        direction, `c_prior`), but the true state may then be 1 / g times the estimate, so the controller
        backs the bound of that row off by 1 - g (`backoff_fractions`), while the model has not taken the
        gain on, for as long as the ambiguity stands: the hedge stays after the bank closes, since no later
        data tell the two apart either. The hedge is the row's latest such fit; a fit with another
        hypothesis on top, or with the family further behind, does not withdraw it: in closed loop neither
        is evidence against the sensor reading (tried: withdrawing on a family that fell more than
        `hedge_nats` behind A took the hedge off in the linear model's runs of
        tuning/sensor-channel1-065-x1-bound-105, where A's free F absorbs the plant's tanh bend at
        x1 ~ 1.4 better than the true sensor family: 120 -> 251 violations over seeds 0-9)."""
        return [(i, g, C) for i, (g, C) in sorted(self._hedge.items())]

    def sensor_backoff(self) -> list[tuple[str, float]]:
        """The one-number sensor explanations the onset supports while the bank is open, whatever wins:
        [(family, g)] for each uniform or one-channel gain g < 1 (its rows read g times what they read at
        the event) whose onset term adds at least `backoff_evidence` nats over the best hypothesis that
        keeps the sensor. g is the gain fitted at the family's most likely change point: the window's fit
        plus one Gauss-Newton step on the jump there.

        After a uniform sensor gain the window cannot tell it from an actuator gain (module doc), and the
        window's own fit of g is weak (the scale of C is seen only through G = C B0: tuning
        sensor-gain-080-x1-bound-105 seed 0, samples 10-20 after the change, g = 0.90, 1.05, 0.99 for a
        true 0.80), while the jump at the change pins it (0.797, 0.801, 0.804), with 4-10 nats of
        evidence, under the 8 + 8 a decision for C needs (c_prior, sensor_onset). Meanwhile the filter
        reads the state as g x and the plan rides the bound with the true state at x_max / g: the
        controller backs the bound off on the rows the family scales (`backoff_fractions`) until the bank
        closes."""
        if not self.open or not self._backoff or self.cfg.backoff_evidence <= 0:
            return []
        return [(f, g) for f, (g, ev) in self._backoff.items()
                if g is not None and ev >= self.cfg.backoff_evidence and 0.0 < g < 1.0]

    def backoff_fractions(self, model: LatentModel, frame: np.ndarray | None = None) -> np.ndarray | None:
        """Per output row i, the fraction 1 - g / g_now,i of its bound to back off for the gains of
        `sensor_backoff`, where g_now,i is the diagonal of C_now C_event^-1 (what the model's sensor C_now has
        moved that row by since the event: the margin is gone once the model has taken the gain on; with the
        controller's sensor `frame` T, the sensor read is C_now T^-1); None when
        there is nothing to back off for. Only the diagonal: the full map C_now^-1 D C_event also moves the
        cross terms, and weighed by the other state's bound (3 on x1 in the x2-bound cases) they closed the x2
        band (tuning/sensor-channel2-050-x2-bound-100: harm 1.20 -> 18.9, the loop locked up)."""
        bo = self.sensor_backoff()
        hg = self._hedge
        if not bo and not hg:
            return None
        C_now = model.structural_sensor()                          # only when there is a gain to weigh
        if frame is not None:                                       # the sensor as seen through x = T z
            C_now = np.linalg.solve(frame.T, C_now.T).T

        def moved(C_ref: np.ndarray) -> np.ndarray:                 # diag of C_now C_ref^-1
            return np.diag(np.linalg.solve(C_ref.T, C_now.T).T)

        # (row, g, the diagonal it is weighed against): the onset's gains against the event's sensor, the
        # hedge's against the sensor of the window that fitted it
        gains: list[tuple[int, float, np.ndarray]] = []
        if bo:
            rel = moved(self._C0)
            gains += [(i, g, rel) for fam, g in bo for i in GAIN_ROWS[fam]]
        gains += [(i, g, moved(C_ref)) for i, (g, C_ref) in hg.items()]
        frac = np.zeros(len(C_now))
        for i, g, r in gains:
            if r[i] > 0 and g < r[i]:
                frac[i] = max(frac[i], 1.0 - g / r[i])
        return frac if frac.any() else None

    def _gain_batch(self, pairs: list[tuple[str, bool]], Sxx: np.ndarray, Sx1: np.ndarray) -> _GainBatch:
        """The one-number sub-families `pairs` (a uniform or one channel's gain, with G = C B0 or G free)
        as one batch: which rows of C0 the gain scales, which have G free, and their sensors and [F | G]."""
        C0, A0, B0 = self._C0, self._A0, self._B0
        rows, free, rows2, free2 = _gain_rows(tuple(pairs))
        all_free, no_free = bool(free.all()), not free.any()
        S0u, S1u, Suu = Sxx[:2, 2], Sx1[2], max(float(Sxx[2, 2]), 1e-12)

        def sensors(th: np.ndarray, r: np.ndarray) -> np.ndarray:    # th (m,), r (m, 2) -> (m, 2, 2)
            return (1.0 + r * (th[:, None] - 1.0))[:, :, None] * C0[None]

        def wof(Cs: np.ndarray, fr: np.ndarray) -> np.ndarray:       # [F | G] (m, 2, 3)
            F = Cs @ A0 @ np.linalg.inv(Cs)
            if all_free:            # a batch is one hypothesis' families: G free in all rows or in none
                G = _profiled_g(F, S0u, S1u, Suu)
            elif no_free:
                G = Cs @ B0
            else:
                G = np.where(fr[:, None], _profiled_g(F, S0u, S1u, Suu), Cs @ B0)
            return np.concatenate([F, G[:, :, None]], axis=2)

        return _GainBatch(tuple(pairs), rows, free, sensors, wof, rows2, free2)

    @staticmethod
    def _gain_jac(gb: _GainBatch, th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sensors, [F | G] and the forward differences -d[F | G]/d th (step 1e-6) of a batch at th (K,);
        and the sensors at th + 1e-6 (the same numbers `gb.sensors(th + 1e-6, gb.rows)` gives)."""
        K, h = len(th), 1e-6
        Cs = gb.sensors(np.concatenate([th, th + h]), gb.rows2)
        W = gb.wof(Cs, gb.free2)
        return Cs[:K], W[:K], (W[:K] - W[K:]) / h, Cs[K:]

    def _gain_fit(self, gb: _GainBatch, Sxx: np.ndarray, Sx1: np.ndarray) -> np.ndarray:
        """The batch's window fits th (K,): Gauss-Newton as `_gauss_newton`, warm-started, stored."""
        keys = [("B+C:" if g else "") + f for f, g in gb.pairs]
        known = [self._theta.get(k) for k in keys]
        th = np.array([1.0 if v is None else float(v[0]) for v in known])
        S1x = Sx1.T
        for _ in range(self.cfg.gn_iters if any(v is None for v in known) else self.cfg.warm_iters):
            _, W, Ms, _ = self._gain_jac(gb, th)
            JtJ = np.einsum("kab,kab->k", Ms, Ms @ Sxx)
            Jtr = np.einsum("kab,kab->k", Ms, S1x[None] - W @ Sxx)
            with np.errstate(all="ignore"):
                th = th - np.where(JtJ > 0, Jtr / JtJ, 0.0)
            th[~(np.isfinite(th) & (np.abs(th) > 1e-3))] = 1.0     # keep C invertible
        for k, v in zip(keys, th.tolist()):
            self._theta[k] = np.array([v])
        return th

    def _gain_scores(self, gb: _GainBatch, th: np.ndarray, X: np.ndarray | None, W0: np.ndarray,
                     Sxx: np.ndarray, Sx1: np.ndarray, S11: np.ndarray,
                     n: int) -> tuple[np.ndarray, np.ndarray]:
        """`_sensor_score` of a batch of one-number sub-families from their window fits th (`_gain_fit`),
        all at once: the same jump steps and onset as there, batched."""
        K = len(th)
        free = gb.free
        S1x = Sx1.T
        h = 1e-6
        pen = (1.0 + 2.0 * free) * 0.5 * np.log(n)
        if X is None:
            Cs, W, _, _ = self._gain_jac(gb, th)
            sc = _loglik_rss2(self._rss(W, Sxx, Sx1, S11), n) - pen
            return sc, sc
        # the jump steps: one Gauss-Newton step per change point j on the window plus the jump at j
        Cs, W, Ms, Ch = self._gain_jac(gb, th)
        JtJ = np.einsum("kab,kab->k", Ms, Ms @ Sxx)
        Jtr = np.einsum("kab,kab->k", Ms, S1x[None] - W @ Sxx)
        Wt2 = self._wt(np.concatenate([Cs, Ch]))          # at th and at th + h, one batch
        Wt = Wt2[:K]
        Mt = (Wt - Wt2[K:]) / h
        x, y1 = X[:, :3], X[:, 3:]
        J = _per_sample(Mt, x)                                                  # (K, L+1, 2)
        r = y1[None] - _per_sample(Wt, x)
        with np.errstate(all="ignore"):
            step = -(Jtr[:, None] + (J * r).sum(axis=2)) / (JtJ[:, None] + (J * J).sum(axis=2))
        step[~np.isfinite(step)] = 0.0
        ths = np.concatenate([th[:, None], th[:, None] + step], axis=1)         # (K, L+2)
        m = ths.shape[1]
        rows_m, free_m = _repeated(gb.pairs, m)
        Cs = gb.sensors(ths.ravel(), rows_m)
        Wc, Wt = gb.wof(Cs, free_m), self._wt(Cs)
        R = self._rss(Wc, Sxx, Sx1, S11)
        ell = self._ell(X, W0, Wc, Wt, R / n, diag=m, r_old=self._old_residuals(X, W0))   # (K m,): ell[h, h % m]
        lw = _loglik_rss2(R, n)
        lc = (lw + ell).reshape(K, m)
        # the gain at the most likely change point (column 0 is "no onset in sight": no jump gain then)
        for pair, j, gj in zip(gb.pairs, np.argmax(lc, axis=1).tolist(), ths.tolist()):
            self._jump_g[pair] = float(gj[j]) if j > 0 else None
        return _logsumexp(lc) - np.log(m) - pen, lw.reshape(K, m)[:, 0] - pen   # column 0: the window's fit

    def _sensor_score(self, fam: str, free_g: bool, X: np.ndarray | None, W0: np.ndarray, Sxx: np.ndarray,
                      Sx1: np.ndarray, S11: np.ndarray, n: int) -> tuple[float, float]:
        """BIC score of one sensor sub-family (G = C B0, or G free), the onset marginalised if X is given;
        and the same without the onset term."""
        f = self._wcg(Sx1, Sxx) if free_g else self._wc
        th = self._gauss_newton(fam, Sxx, Sx1, f, ("B+C:" if free_g else "") + fam)
        d = len(th) + (2 if free_g else 0)
        if X is not None:
            # each change point j has its own sensor: the window's fit plus one Gauss-Newton step that
            # also explains the jump at j (j = -1: no jump in sight, the window's fit)
            ths = np.vstack([th, th + self._jump_steps(fam, th, X, Sxx, Sx1, f)])
            Cs = self._sensor(fam, ths)
            Wc, Wt = f(Cs), self._wt(Cs)
            R = self._rss(Wc, Sxx, Sx1, S11)
            lw = _loglik_rss2(R, n)
            lc = lw + self._ell(X, W0, Wc, Wt, R / n, diag=len(ths), r_old=self._old_residuals(X, W0))  # ell[k, k]
            sc = float(_logsumexp(lc[None])[0] - np.log(len(ths)))
            sc0 = float(lw[0])                                          # row 0: the window's fit
        else:
            Wc = f(self._sensor(fam, th[None]))
            sc = sc0 = float(_loglik_rss2(self._rss(Wc, Sxx, Sx1, S11), n)[0])
        pen = d * 0.5 * np.log(n)
        return sc - pen, sc0 - pen

    def _wcg(self, Sx1: np.ndarray, Sxx: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """[F | G] for C (k, 2, 2) with F = C A0 C^-1 and G its least-squares fit given F (profiled):
        G = (sum u y1 - F sum u y0) / sum u^2."""
        S0u, S1u, Suu = Sxx[:2, 2], Sx1[2], max(float(Sxx[2, 2]), 1e-12)

        def f(cs: np.ndarray) -> np.ndarray:
            C = cs.reshape(-1, 2, 2)
            F = C @ self._A0 @ np.linalg.inv(C)
            return np.concatenate([F, _profiled_g(F, S0u, S1u, Suu)[:, :, None]], axis=2)
        return f

    @staticmethod
    def _rss(Ws: np.ndarray, Sxx: np.ndarray, Sx1: np.ndarray, S11: np.ndarray) -> np.ndarray:
        """Sum of residual outer products (H, 2, 2) of each [F | G] in Ws over the window."""
        WS = Ws @ Sx1
        return S11 - WS - WS.transpose(0, 2, 1) + Ws @ Sxx @ Ws.transpose(0, 2, 1)

    def _onset_samples(self) -> np.ndarray:
        """(L+1, 5): the samples before the event, then the event's own first sample (read-only; the same
        array for every fit of a window)."""
        assert self._q is not None
        c = self._onset_c
        if c is None or c[0] is not self._pre or c[1] is not self._q:
            X = np.vstack([self._pre, self._q[None, :]])
            X.setflags(write=False)
            c = self._onset_c = (self._pre, self._q, X)
        return c[2]

    def _old_residuals(self, X: np.ndarray, W0: np.ndarray) -> np.ndarray:
        """(1, L+1, 2): the residuals y1 - W0 x of the model at the event on the onset samples, as `_ell`
        computes them (read-only; once a window: X and W0 are the same arrays for each of its fits)."""
        c = self._r_old_c
        if c is None or c[0] is not X or c[1] is not W0:
            r = X[:, 3:][None] - _per_sample(W0[None], X[:, :3])
            r.setflags(write=False)
            c = self._r_old_c = (X, W0, r)
        return c[2]

    def _event_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F0 = C0 A0 C0^-1, G0 = C0 B0 and [F0 | G0] of the model at the event (read-only; computed once
        a window: the same arrays for each of its fits)."""
        c = self._event_c
        if c is None or c[0] is not self._A0 or c[1] is not self._B0 or c[2] is not self._C0:
            A0, B0, C0 = self._A0, self._B0, self._C0
            F0 = C0 @ A0 @ np.linalg.inv(C0)
            G0 = C0 @ B0
            W0 = _w(F0, G0)
            for a in (F0, G0, W0):
                a.setflags(write=False)
            c = self._event_c = (A0, B0, C0, F0, G0, W0)
        return c[3], c[4], c[5]

    def _wt(self, cs: np.ndarray) -> np.ndarray:
        """[F | G] (k, 2, 3) of the step at which the sensor changes to C: y[tau] = C A0 C0^-1 y[tau-1]
        + C B0 u[tau-1] (the state is continuous; it was still seen through C0)."""
        C = cs.reshape(-1, 2, 2)
        return np.concatenate([C @ self._A0C0i, (C @ self._B0)[:, :, None]], axis=2)

    def _sensor(self, fam: str, th: np.ndarray) -> np.ndarray:
        """The sensor matrices (k, 2, 2) of a sub-family for parameters th (k, d)."""
        C0 = self._C0
        if fam == "full":
            return th.reshape(-1, 2, 2)
        if fam == "uniform":
            return th[:, 0, None, None] * C0
        Cs = np.repeat(C0[None], len(th), axis=0)
        row = 0 if fam == "channel1" else 1
        Cs[:, row, :] *= th[:, :1]
        return Cs

    def _start_theta(self, fam: str) -> np.ndarray:
        return self._C0.ravel().copy() if fam == "full" else np.ones(1)

    def _jac(self, fam: str, th: np.ndarray, f: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray,
                                                                                                 np.ndarray]:
        """f(sensor) at th and the forward differences -d f / d th_j (d, 2, 3), step 1e-6."""
        h = 1e-6
        d = len(th)
        Ws = f(self._sensor(fam, th + _steps(d, h)))
        return Ws[0], (Ws[0] - Ws[1:]) / h

    def _jump_steps(self, fam: str, th: np.ndarray, X: np.ndarray, Sxx: np.ndarray,
                    Sx1: np.ndarray, f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """(L+1, d): for each candidate change point j (a row of X), one Gauss-Newton step from the
        window's fit th on the window's residuals plus the jump residual at j, y1 - Wt(th) x (`_wt`)."""
        W, Ms = self._jac(fam, th, f)
        JtJ = np.einsum("jab,kab->jk", Ms, Ms @ Sxx)
        Jtr = np.einsum("jab,ab->j", Ms, Sx1.T - W @ Sxx)
        Wt, Mt = self._jac(fam, th, self._wt)
        x, y1 = X[:, :3], X[:, 3:]
        J = np.einsum("jab,ib->iaj", Mt, x)                # (L+1, 2, d): d r_jump / d th
        r = y1 - x @ Wt.T                                  # (L+1, 2)
        lhs = JtJ[None] + np.einsum("iaj,iak->ijk", J, J)
        rhs = Jtr[None] + np.einsum("iaj,ia->ij", J, r)
        try:
            with np.errstate(all="ignore"):
                step = -np.linalg.solve(lhs, rhs[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:    # a singular system (no excitation): minimum-norm steps
            step = -np.array([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(lhs, rhs)])
        step[~np.isfinite(step).all(axis=1)] = 0.0
        return step

    @staticmethod
    def _ell(X: np.ndarray, W0: np.ndarray, Ws: np.ndarray, Wt: np.ndarray, S: np.ndarray,
             diag: int | None = None, r_old: np.ndarray | None = None) -> np.ndarray:
        """Log densities (H, L+2) of the samples around the onset for each change point.

        The window fits above see only samples from after the event, where a sensor change C and an
        actuator or dynamics change with the same output-space (F, G) are the same model. At the change
        itself they are not: the true state is continuous, so a sensor change makes y jump at once
        (`_wt`), while a change of A or B shows only through the next state (its transition is its
        (F, G): Wt = Ws). For the change point at row j of X (L pre-event samples, then the event's own
        first sample): the samples before j follow the model at the event, the one at j the
        hypothesis' transition Wt, the later ones its window fit Ws; column 0 is "before all of them"
        (the onset is out of sight: every sample at Ws). Densities N(0, S_h), S_h the hypothesis'
        residual covariance in the window (which starts after the event's own sample)."""
        H, L = len(Ws), len(X) - 1
        x, y1 = X[:, :3], X[:, 3:]
        s00, s01, s10, s11 = (S + _RIDGE2).reshape(H, 4).T
        det = s00 * s11 - s01 * s10
        Si = np.empty((H, 2, 2))
        Sf = Si.reshape(H, 4)
        Sf[:, 0], Sf[:, 3] = s11 / det, s00 / det
        Sf[:, 1] = Sf[:, 2] = -0.5 * (s01 + s10) / det
        const = -0.5 * (np.log(det) + 2 * LOG2PI)

        def logp(r: np.ndarray) -> np.ndarray:      # residuals (H, L+1, 2) -> (H, L+1)
            return const[:, None] - 0.5 * np.einsum("hia,hab,hib->hi", r, Si, r)

        def res(W: np.ndarray) -> np.ndarray:       # (H, 2, 3) -> (H, L+1, 2)
            return y1[None] - _per_sample(W, x)

        r_reg = res(Ws)
        if r_old is None:   # the model at the event is the same for every row: its residuals once
            r_old = res(W0[None])
        # (einsum's products for one entry do not depend on the other entries: the same numbers as H copies)
        if diag is None:
            reg = logp(r_reg)
            old = logp(np.repeat(r_old, H, axis=0))
            c_old, c_reg = _prefix_suffix(old, reg)     # sums over i < j (of old), over i >= j (of reg)
            trans = reg if Wt is Ws else logp(res(Wt))
            js = np.arange(L + 1)
            ell = c_old[:, js] + trans[:, js] + c_reg[:, js + 1]
            return np.concatenate([c_reg[:, :1], ell], axis=1)
        # row h needs column h % diag only, the change point j = h % diag - 1: its samples before j at the
        # model at the event, the one at j at the transition, the later ones at the fit. One grid holds
        # each row's residuals in those places (the transition's from the same products at j alone), so
        # one density pass and the same sums in the same order as the three grids of the full form
        hs, j, j1, before = _diag_places(H, L, diag)
        r = np.where(before, r_old, r_reg)
        r[hs, j] = y1[j] - np.einsum("hab,hb->ha", Wt[hs], x[j])
        lg = logp(r)
        c_old, c_reg = _prefix_suffix(lg, lg)       # sums over i < j, over i > j
        out = c_reg[:, 0].copy()                                   # col 0: every sample at the fit
        out[hs] = c_old[hs, j] + lg[hs, j] + c_reg[hs, j1]
        return out

    def _wc(self, cs: np.ndarray) -> np.ndarray:
        """[F | G] (k, 2, 3) of the sensor hypothesis for C (k, 2, 2) or c (k, 4): F = C A0 C^-1, G = C B0."""
        C = cs.reshape(-1, 2, 2)
        return np.concatenate([C @ self._A0 @ np.linalg.inv(C), (C @ self._B0)[:, :, None]], axis=2)

    def _gauss_newton(self, fam: str, Sxx: np.ndarray, Sx1: np.ndarray,
                      f: Callable[[np.ndarray], np.ndarray] | None = None, key: str | None = None) -> np.ndarray:
        """Gauss-Newton on a sensor sub-family's parameters th for the residuals r_i = y1_i - W x_i,
        W = [F | G] of its C(th), x_i = (y0_i, u_i), with the forward-difference Jacobian of W (step
        1e-6), warm-started from the last refit (`warm_iters` iterations then: the window moves by
        `every` samples between refits, so one step keeps up). J_j x_i = M_j x_i with M_j = -dW/dth_j, so J^T J =
        [sum(M_j * M_k Sxx)] and J^T r = [sum(M_j * (Sx1^T - W Sxx))]: statistics only."""
        f = self._wc if f is None else f
        key = fam if key is None else key
        th = self._theta.get(key)
        iters = self.cfg.gn_iters if th is None else self.cfg.warm_iters
        th = self._start_theta(fam) if th is None else th.copy()
        S1x = Sx1.T
        for _ in range(iters):
            W, Ms = self._jac(fam, th, f)
            JtJ = np.einsum("jab,kab->jk", Ms, Ms @ Sxx)
            Jtr = np.einsum("jab,ab->j", Ms, S1x - W @ Sxx)
            th = th + _lsq(JtJ, -Jtr)
            if abs(np.linalg.det(self._sensor(fam, th[None])[0])) < 1e-3:   # keep C invertible
                th = self._start_theta(fam)
                break
        self._theta[key] = th
        if key == "full":
            self._c_est = th.reshape(2, 2)
        return th

    def scores(self) -> dict[str, float]:
        """The latest scores (nats) of the hypotheses, {} before the first fit."""
        return dict(self._scores)

    def posterior(self) -> dict[str, float]:
        """P(hypothesis | window) from the scores (the BIC approximation of the evidence times the
        prior): sums to 1. Before a fit or while closed: all mass on the current winner. In a window on
        trial (`start`) its "none" is the model as it stands, the decision it keeps: that mass is reported
        under the decision's name (a rival of the same name there is a further change of those blocks)."""
        sc = self._scores
        if not self.open or not sc:
            return {self.winner: 1.0}
        trial = self._shelf is not None and self.winner != "none"
        if self._post is None or self._post[0] is not sc or self._post_trial != (trial, self.winner):
            # the scores change only at a refit (and the naming with the trial and the winner)
            self._post_trial = (trial, self.winner)
            m = max(sc.values())
            w = {k: float(np.exp(v - m)) for k, v in sc.items()}
            tot = sum(w.values())
            post = {k: v / tot for k, v in w.items()}
            if trial and "none" in post:
                post[self.winner] = post.get(self.winner, 0.0) + post.pop("none")
            self._post = (sc, post)
        return dict(self._post[1])
