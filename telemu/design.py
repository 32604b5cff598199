"""`telemu design`: the loops of a config, analysed as implemented (docs/design-analysis.md).

Every loop is a discrete transfer function in z at the tick T, built from
the controllers exactly as master/ and slave/ run them (backward-difference
derivatives, the PID's integral, the MTC's ZOH-stepped F(s)) and the arm's
exact ZOH model. A regulated delay of N ticks is z^-N, which on the unit
circle is exactly e^{-j w N T}: no Pade approximation anywhere.

For each loop: the gain margin at its worst -180 deg crossing, the phase
margin at its gain crossovers, the delay margin (the extra delay the loop
tolerates: PM / w_c), the peak sensitivity max |1 / (1 + L)|, and whether
the closed loop is stable, from its poles (the roots of den(z) + num(z)).
The ASP's M gains of eq. 11 are given for a chosen N_s (eq. 12-13).
"""

from __future__ import annotations

import functools
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from telemu.common.plant import ArmParams, zoh
from telemu.common.process import StartupError
from telemu.common.recording import write_figure
from telemu.config import Config

Poly = np.ndarray
"""Polynomial coefficients in z, highest power first."""
ONE = np.ones(1)
ASYMPTOTE = 1e6
"""|L| beyond this is the low-frequency asymptote of an integrating loop, not a crossing (a real
crossing there would mean a gain margin under 1e-6)."""
MARGINAL = 1e-9
"""A closed-loop pole within this of the unit circle is marginal: neither decaying nor growing."""


def plant(params: ArmParams, T: float) -> tuple[Poly, Poly]:
    """theta/u of the arm's exact ZOH model (common/plant.py): (g1 (z - p22) + p12 g2) / ((z-1)(z-p22))."""
    p12, p22, g1, g2 = zoh(params.B / params.J, params.Kt / params.J, T)
    return np.array([g1, -g1 * p22 + p12 * g2]), np.polymul([1.0, -1.0], [1.0, -p22])


def pd(kp: float, kd: float, T: float) -> tuple[Poly, Poly]:
    """kp + kd (1 - z^-1) / T: the ASP's M with its backward difference (master/controllers.py)."""
    return np.array([kp + kd / T, -kd / T]), np.array([1.0, 0.0])


def pid(kp: float, ki: float, kd: float, T: float) -> tuple[Poly, Poly]:
    """kp + ki T z / (z - 1) + kd (z - 1) / (T z): master/pid.py, whose integral includes e_k."""
    num = np.polyadd(np.polyadd(kp * np.array([1.0, -1.0, 0.0]), ki * T * np.array([1.0, 0.0, 0.0])),
                     kd / T * np.array([1.0, -2.0, 1.0]))
    return num, np.array([1.0, -1.0, 0.0])


def mtc(nominal: ArmParams, k: float, law: str, T: float) -> tuple[Poly, Poly]:
    """The MTC's u_aux / e (slave/mtc.py), F(s) = 1/(s(s+a)) stepped by ZOH: corrected
    -(J k / Kt)(2 + k F); the literal eq. 57 +(J k / Kt) k F (so its loop gain is negated)."""
    a = nominal.B / nominal.J
    e = math.exp(-a * T)
    f_num = np.array([a * T - 1 + e, 1 - e - a * T * e]) / a**2
    f_den = np.polymul([1.0, -1.0], [1.0, -e])
    gain = nominal.J * k / nominal.Kt
    if law == "corrected":
        return gain * np.polyadd(2 * f_den, k * f_num), f_den
    return -gain * k * f_num, f_den


def series(*parts: tuple[Poly, Poly]) -> tuple[Poly, Poly]:
    num, den = np.array([1.0]), np.array([1.0])
    for n, d in parts:
        num, den = np.polymul(num, n), np.polymul(den, d)
    return num, den


def delay(ticks: int) -> tuple[Poly, Poly]:
    den = np.zeros(ticks + 1)
    den[0] = 1.0
    return np.array([1.0]), den


@dataclass
class Margins:
    name: str
    what: str
    num: Poly = field(repr=False)
    den: Poly = field(repr=False)
    T: float
    gain_margin: float = math.inf
    """1 / |L| at the -180 deg crossing where |L| is largest; inf if the phase never crosses."""
    phase_crossover_rad_s: float = math.nan
    phase_margin_deg: float = math.inf
    gain_crossover_rad_s: float = math.nan
    delay_margin_s: float = math.inf
    peak_sensitivity: float = math.nan
    peak_sensitivity_rad_s: float = math.nan
    max_pole: float = math.nan
    """The largest closed-loop pole magnitude: below 1 is stable."""
    modes: list[dict[str, float]] = field(default_factory=list)
    """The closed-loop poles on or outside the unit circle: |z|, frequency (rad/s) and growth (/s)."""
    restoring_gain: float | None = None
    """For an unstable loop: the loop gain scaled by less than this is stable (checked), if found."""
    closed_loop: np.ndarray | None = field(default=None, repr=False)
    """The closed loop as a state-space matrix, where the roots of den + num are not to be trusted
    (the smo with a mismatch: see `smo_closed_loop`); its eigenvalues are then the poles."""
    loop_at: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    """L(z) evaluated factor by factor, where num / den expanded would lose it to rounding; num and
    den are then unused (both 1)."""

    @property
    def stable(self) -> bool:
        return self.max_pole < 1.0 - MARGINAL

    @property
    def verdict(self) -> str:
        return "stable" if self.stable else "marginal" if self.max_pole <= 1.0 + MARGINAL else "unstable"

    @property
    def margins_defined(self) -> bool:
        """Margins and sensitivity measure how far a stable loop is from instability; of an unstable
        or marginal one they are not margins, and are not given."""
        return self.stable

    def table(self) -> dict[str, object]:
        """Every figure, JSON-ready: None where it is not defined (`telemu design --json`)."""
        defined = self.margins_defined

        def number(x: float) -> float | None:
            return float(x) if defined and math.isfinite(x) else None

        return {"name": self.name, "what": self.what, "verdict": self.verdict, "max_pole": self.max_pole,
                "gain_margin": number(self.gain_margin), "phase_crossover_rad_s": number(self.phase_crossover_rad_s),
                "phase_margin_deg": number(self.phase_margin_deg),
                "gain_crossover_rad_s": number(self.gain_crossover_rad_s),
                "delay_margin_s": number(self.delay_margin_s), "peak_sensitivity": number(self.peak_sensitivity),
                "peak_sensitivity_rad_s": number(self.peak_sensitivity_rad_s),
                "why_no_margins": None if defined else f"{self.verdict}: margins are not defined",
                "modes": self.modes, "restoring_gain": self.restoring_gain}

    def response(self, w: np.ndarray) -> np.ndarray:
        wT = np.asarray(w) * self.T
        if self.loop_at is not None:
            return self.loop_at(np.exp(1j * wT))
        return evaluate(self.num, wT) / evaluate(self.den, wT)


GAP = 16
"""Runs of zeros longer than this are skipped by an exponential (see `evaluate`)."""


def evaluate(p: Poly, wT: np.ndarray) -> np.ndarray:
    """p(z) at z = exp(j wT). A delay of N ticks makes p a few runs of coefficients between long runs
    of zeros: each run is evaluated by Horner's rule and shifted by z^m = exp(j m wT), so a run of
    zeros costs one exponential rather than one step of Horner's rule per zero."""
    wT = np.asarray(wT, dtype=float)
    z = np.exp(1j * wT)
    nonzero = np.flatnonzero(p)
    if len(nonzero) == 0:
        return np.zeros_like(z)
    degree = len(p) - 1
    # Runs of nonzero coefficients, split where more than GAP zeros lie between two of them.
    splits = np.flatnonzero(np.diff(nonzero) > GAP) + 1
    total = np.zeros_like(z)
    for run in np.split(nonzero, splits):
        first, last = int(run[0]), int(run[-1])
        part = np.polyval(p[first : last + 1], z)
        shift = degree - last
        total += part * np.exp(1j * wT * shift) if shift else part
    return total


def frequencies(T: float, points: int = 400_000) -> np.ndarray:
    """A log grid from 1e-4 rad/s to the Nyquist frequency pi/T, dense enough to resolve a
    delay of thousands of ticks (phase steps of a few mrad)."""
    return np.logspace(-4, math.log10(math.pi / T * 0.999999), points)


def analyse(m: Margins, w: np.ndarray | None = None) -> Margins:
    w = frequencies(m.T) if w is None else w
    L = m.response(w)
    mag = np.abs(L)
    # Phase crossings of -180 deg: Im L changes sign where Re L < 0.
    im = L.imag
    # A loop with two integrators sits at -180 deg as w -> 0, where |L| -> inf: that asymptote is
    # not a crossing.
    cross = np.flatnonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (L.real[:-1] < 0) & (mag[:-1] < ASYMPTOTE))
    if len(cross):
        largest = mag[cross].max()
        worst = next(i for i in cross if mag[i] >= largest * (1 - 1e-9))  # the lowest such frequency
        wc = _refine(m, w[worst], w[worst + 1], lambda v: v.imag)
        m.gain_margin = 1.0 / abs(m.response(np.array([wc]))[0])
        m.phase_crossover_rad_s = wc
    # Gain crossovers: |L| = 1.
    above = mag > 1.0
    gains = np.flatnonzero(above[:-1] != above[1:])
    for i in gains:
        wg = _refine(m, w[i], w[i + 1], lambda v: abs(v) - 1.0)
        phase = math.degrees(np.angle(m.response(np.array([wg]))[0]))
        pm = 180.0 + phase if phase <= 0 else phase - 180.0
        if pm < m.phase_margin_deg:
            m.phase_margin_deg, m.gain_crossover_rad_s = pm, wg
        m.delay_margin_s = min(m.delay_margin_s, math.radians(pm) / wg if pm > 0 else 0.0)
    m.peak_sensitivity, m.peak_sensitivity_rad_s = peak_sensitivity(m, w, L)
    poles = closed_loop_poles(m)
    m.max_pole = float(np.max(np.abs(poles)))
    m.modes = modes_of(poles, m.T)
    if m.verdict == "unstable" and m.gain_margin < 1.0 and m.closed_loop is None:
        # Below the worst crossing's 1/|L| the Nyquist curve no longer encircles -1 there; checked.
        scaled = np.roots(np.polyadd(m.den, 0.99 * m.gain_margin * m.num))
        m.restoring_gain = m.gain_margin if np.max(np.abs(scaled)) < 1.0 - MARGINAL else None
    return m


def closed_loop_poles(m: Margins) -> np.ndarray:
    """The roots of den + num, or the eigenvalues of m.closed_loop where it is given."""
    return np.roots(np.polyadd(m.den, m.num)) if m.closed_loop is None else np.linalg.eigvals(m.closed_loop)


def modes_of(poles: np.ndarray, T: float) -> list[dict[str, float]]:
    """The poles on or outside the unit circle, one of each conjugate pair: |z|, the frequency
    |arg z| / T and the growth ln|z| / T per second."""
    out = [{"abs_z": float(abs(z)), "rad_s": float(abs(np.angle(z)) / T), "growth_per_s": float(math.log(abs(z)) / T)}
           for z in poles if abs(z) >= 1.0 - MARGINAL and z.imag >= 0]
    return sorted(out, key=lambda mode: -mode["abs_z"])


def peak_sensitivity(m: Margins, w: np.ndarray | None = None, L: np.ndarray | None = None) -> tuple[float, float]:
    """max |1 / (1 + L)| on the grid, refined around the grid's peak, and where (rad/s)."""
    w = frequencies(m.T) if w is None else w
    L = m.response(w) if L is None else L
    peak = int(np.argmax(1.0 / np.abs(1.0 + L)))
    # The peak of a loop passing close to -1 is sharp: look again, finely, around the grid's.
    local = np.linspace(w[max(peak - 1, 0)], w[min(peak + 1, len(w) - 1)], 4001)
    s_local = 1.0 / np.abs(1.0 + m.response(local))
    best = int(np.argmax(s_local))
    return float(s_local[best]), float(local[best])


def _refine(m: Margins, lo: float, hi: float, f) -> float:
    """Bisection on f(L(jw)) between two grid points where it changes sign."""
    flo = f(m.response(np.array([lo]))[0])
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        fm = f(m.response(np.array([mid]))[0])
        if (fm > 0) == (flo > 0):
            lo, flo = mid, fm
        else:
            hi = mid
    return 0.5 * (lo + hi)


def eq11_gains(nominal: ArmParams, round_trip_s: float, ns: float) -> tuple[float, float]:
    """The paper's eq. 11: (kPMasp, kDMasp) for sensitivity N_s and delay L."""
    factor = (1.451 - 1.508 / ns) / round_trip_s
    return factor * nominal.B / nominal.Kt, factor * nominal.J / nominal.Kt


MAX_ROUND_TRIP_TICKS = 2000
"""The closed-loop polynomial has a degree of about the round trip in ticks, and its roots take
time with the cube of it: 2000 ticks (2 s at 1 ms; the paper's is 800) take about 15 s here."""


def _analysable_round_trip(config: Config) -> None:
    """StartupError unless `telemu design` can analyse the config's round trip (and its model's)."""
    N = max(config.round_trip_ticks, config.master_setup.model_delay_ticks)
    if N > MAX_ROUND_TRIP_TICKS:
        raise StartupError("regulator", f"telemu design analyses round trips of up to {MAX_ROUND_TRIP_TICKS} "
                                        f"ticks; this config's is {N}")


def loops(config: Config) -> list[Margins]:
    """Every loop of `config` that has a linear model, analysed: its scheme's (master/schemes.py
    names what is analysed of each), then the slave's MTC on the actual arm."""
    _analysable_round_trip(config)
    design = scheme_design(config.master.configuration)
    out = design.loops(config) if design is not None else []
    s = config.slave
    if s.mtc.law != "off":
        actual = config.slave_setup.actual_params
        Cm = mtc(config.plant.params, s.mtc.k, s.mtc.law, config.T)
        out.append(Margins("mtc", f"the slave's MTC ({s.mtc.law}, k {s.mtc.k:g}) on the actual arm "
                                  f"(J {actual.J:g}, B {actual.B:g})", *series(Cm, plant(actual, config.T)),
                           config.T))
    return [analyse(loop) for loop in out]


def _model(config: Config) -> tuple[Poly, Poly]:
    """P_n: the arm's nominal ZOH model at the tick."""
    return plant(config.plant.params, config.T)


def _pid(config: Config) -> tuple[Poly, Poly]:
    """C: the master's PID."""
    return pid(config.master.pid.kp, config.master.pid.ki, config.master.pid.kd, config.T)


def _set_point(config: Config) -> Margins:
    return Margins("set-point", "C P_n: the PID on the delay-free model (the predictor takes the delay out of this "
                                "loop; its DM is delay inside the master, not the network's: see the mismatch range)",
                   *series(_pid(config), _model(config)), config.T)


def mismatch_bracket(model: int, delta: int) -> tuple[Poly, Poly]:
    """1 + z^-(model + delta) - z^-model: what the Smith predictor's feedback is, in units of
    P_n u, when the real round trip is `delta` ticks longer than its model's."""
    real = model + delta
    top = max(model, real)
    num = np.zeros(top + 1)
    num[0] += 1.0
    num[top - real] += 1.0
    num[top - model] -= 1.0
    return num, delay(top)[1]


@dataclass
class Mismatch:
    """The delay mismatch a predictor survives: delta = real round trip - the model's, in ticks,
    over [low, high] (each an edge found, or the bound searched to when `*_bounded`)."""

    name: str
    low: int
    high: int
    low_bounded: bool
    high_bounded: bool
    how: str
    peak_sensitivity: dict[int, float]
    """peak |S| at delta = low, 0 and high."""
    configured: int = 0
    """The config's own delta: the regulated round trip minus master.model_delay_ms's."""
    beyond: dict[int, float] = field(default_factory=dict)
    """The growth (/s) of the largest mode one tick past each edge found (not a search bound)."""

    @property
    def configured_inside(self) -> bool:
        return self.low <= self.configured <= self.high

    def table(self) -> dict[str, object]:
        return {"name": self.name, "low_ticks": self.low, "high_ticks": self.high,
                "configured_ticks": self.configured, "configured_inside": self.configured_inside,
                "low_is_search_bound": self.low_bounded, "high_is_search_bound": self.high_bounded,
                "how": self.how, "peak_sensitivity": {str(k): v for k, v in self.peak_sensitivity.items()},
                "growth_per_s_beyond": {str(k): v for k, v in self.beyond.items()}}


def _edge(stable_at, limit: int) -> tuple[int, bool]:
    """The largest d in [0, limit] with stable_at(d) for every d up to it, given stable_at(0):
    probes 1, 2, 4, ... then bisects (the stable range taken as one interval); and whether the
    search stopped at `limit` rather than at an edge."""
    good, probe = 0, 1
    while probe <= limit and stable_at(probe):
        good, probe = probe, probe * 2
    if probe > limit:
        if limit > good and stable_at(limit):
            return limit, True
        probe = limit
    bad = probe
    while bad - good > 1:
        mid = (good + bad) // 2
        good, bad = (mid, bad) if stable_at(mid) else (good, mid)
    return good, False


def mismatch(config: Config) -> Mismatch | None:
    """A predictor stable with no mismatch: the range of delta over which the loop stays stable
    when the real round trip is the model's plus delta ticks (docs/design-analysis.md), and where
    the config's own round trip lies in it. None for a scheme without a model delay."""
    design = scheme_design(config.master.configuration)
    if design is None or design.mismatch is None:
        return None
    T, N, at = config.T, config.master_setup.model_delay_ticks, design.mismatch

    def loop(delta: int) -> Margins:
        return at(config, delta)

    @functools.cache  # the edges' searches and the growth beyond them ask for some deltas twice
    def largest_pole(delta: int) -> float:
        return float(np.max(np.abs(closed_loop_poles(loop(delta)))))

    def stable_at(delta: int) -> bool:
        return largest_pole(delta) < 1.0 - MARGINAL

    if not stable_at(0):
        return None
    up_limit = MAX_ROUND_TRIP_TICKS - N
    if design.mismatch_is_delay:  # extra pure delay: stable exactly while below the delay margin (Nyquist)
        dm = analyse(loop(0)).delay_margin_s
        high, high_bounded = (up_limit, True) if not math.isfinite(dm) else (math.ceil(dm / T - 1e-9) - 1, False)
    else:
        high, high_bounded = _edge(stable_at, up_limit)
    low, low_bounded = _edge(lambda d: stable_at(-d), N)
    peaks = {delta: peak_sensitivity(loop(delta))[0] for delta in sorted({-low, 0, min(high, up_limit)})}
    # One tick past each edge found, where that loop is still one this analysis takes on.
    edges = [-low - 1] * (not low_bounded and low < N) + [high + 1] * (not high_bounded)
    beyond = {delta: math.log(largest_pole(delta)) / T for delta in edges if N + delta <= MAX_ROUND_TRIP_TICKS}
    return Mismatch(design.mismatch_loop, -low, high, low_bounded, high_bounded, design.mismatch_how, peaks,
                    config.round_trip_ticks - N, beyond)


@dataclass
class AdaptiveChoices:
    """regulator.mode = "adaptive": the round trips its switches can choose, and which the loops survive."""

    shortest: int
    longest: int
    stable: str
    stable_up_to: int | None = None

    def table(self) -> dict[str, object]:
        return {"round_trip_ticks": [self.shortest, self.longest], "stable": self.stable,
                "stable_up_to_ticks": self.stable_up_to}


def adaptive_choices(config: Config, mm: Mismatch | None) -> AdaptiveChoices | None:
    """L_c and L_f each from the configured one up to max_ms, in steps: which of those round trips
    the scheme's loops survive (a switch moves the model's delay with the real one)."""
    design = scheme_design(config.master.configuration)
    if config.regulator.mode != "adaptive" or design is None or design.adaptive is None:
        return None
    N = config.round_trip_ticks
    return design.adaptive(N, 2 * int(config.regulator.tuning.max_ms / config.run.tick_ms), mm)


def _every_choice(shortest: int, longest: int, mm: Mismatch | None) -> AdaptiveChoices:
    """The SP: its set-point loop does not depend on the round trip."""
    return AdaptiveChoices(shortest, longest, "every choice: the set-point loop does not depend on the round trip")


def _choices_within_the_mismatch(shortest: int, longest: int, mm: Mismatch | None) -> AdaptiveChoices:
    """The ASP: its disturbance loop sees the new round trip, and is stable over its mismatch range."""
    if mm is None:
        return AdaptiveChoices(shortest, longest, "none: the disturbance loop is unstable at the configured round trip")
    top = shortest + mm.high
    return AdaptiveChoices(shortest, longest, "every choice" if longest <= top else
                           f"choices up to {top} ticks; longer ones are unstable", top)


@dataclass
class Dynamics:
    """A part of a scheme that is no loop around the delay but can still fail to settle: its poles,
    the slowest one's time constant, and what it means."""

    name: str
    what: str
    poles: np.ndarray = field(repr=False)
    T: float
    settle_s: float
    """A mode slower than this is flagged: the run's length (it never settles within the run), or
    the bound a user set (`telemu design --settle`)."""

    @property
    def max_pole(self) -> float:
        return float(np.max(np.abs(self.poles)))

    @property
    def verdict(self) -> str:
        if self.max_pole > 1.0 + MARGINAL:
            return "unstable"
        if self.max_pole >= 1.0 - MARGINAL:
            return "marginal"
        return "slow" if self.slowest_s > self.settle_s else "settles"

    @property
    def slowest_s(self) -> float:
        """The slowest decaying mode's time constant, -T / ln|z| (inf on the unit circle)."""
        return math.inf if self.max_pole >= 1.0 - MARGINAL else -self.T / math.log(self.max_pole)

    def table(self) -> dict[str, object]:
        return {"name": self.name, "what": self.what, "verdict": self.verdict, "max_pole": self.max_pole,
                "slowest_time_constant_s": self.slowest_s if math.isfinite(self.slowest_s) else None,
                "modes": modes_of(self.poles, self.T)}


def smo_observer_error(config: Config) -> np.ndarray:
    """The SMO observer error's dynamics (master/controllers.py, eqs. 18-30): with e = x_d - x_o,
    sigma = c e_theta + e_omega, u_o(k) = u_o(k-1) + ((1 + d T) sigma(k) - sigma(k-1)) / T and
    e(k+1) = Phi e(k) - Gamma u_o(k) / (K_t/J), the state [e_theta, e_omega, u_o(k-1),
    sigma(k-1)] steps by the matrix returned (its eigenvalues are the error's poles)."""
    T, nominal, smo = config.T, config.plant.params, config.master.smo
    p12, p22, g1, g2 = zoh(nominal.B / nominal.J, nominal.Kt / nominal.J, T)
    phi, gamma = np.array([[1.0, p12], [0.0, p22]]), np.array([g1, g2]) / (nominal.Kt / nominal.J)
    u_o = np.array([(1 + smo.d * T) * smo.c / T, (1 + smo.d * T) / T, 1.0, -1.0 / T])  # u_o(k) from the state
    A = np.zeros((4, 4))
    A[0:2, 0:2] = phi
    A[0:2, :] -= np.outer(gamma, u_o)
    A[2, :] = u_o
    A[3, 0:2] = [smo.c, 1.0]
    return A


def _smo_parts(config: Config) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Phi and Gamma (per A) of the nominal model, K_t/J, and the first row of Phi^N's (0, 1) entry."""
    T, nominal = config.T, config.plant.params
    a = nominal.B / nominal.J
    p12, p22, g1, g2 = zoh(a, nominal.Kt / nominal.J, T)
    N = config.master_setup.model_delay_ticks
    s12 = N * T if a == 0.0 else (1.0 - p22 ** N) / a  # model_propagate: (Phi^N)_12
    return np.array([[1.0, p12], [0.0, p22]]), np.array([g1, g2]), nominal.Kt / nominal.J, s12


def smo_closed_loop(config: Config, delta: int) -> np.ndarray:
    """The smo's closed loop as a state-space matrix, with the arm (taken as the nominal model) R = N
    + delta ticks behind the master and the predictor's model N (master/controllers.py `control`).

    The observer x_o is driven by u(k - N) and u_o, so xi = x_o - x_m(k - N) is driven by u_o alone;
    the feedback x_d = x_m(k - R), so the observer's error is e = eta - xi with eta = x_m(k - R) -
    x_m(k - N) = P_x (z^-R - z^-N) u. That difference vanishes at z = 1; written as P_x (1 - z^-1)
    (a model with no integrator, over two states f, f(k - 1)) times sign v, v the sum of u over the
    ticks between the two delays, the state is [x_m, u(k-1) ... u(k-M), xi, u_o(k-1), sigma(k-1),
    I(k-1), eps(k-1), f, f(k-1)] and every mode of the matrix is one of the loop (the delays' are 0).
    Its eigenvalues are the loop's poles: the roots of the same loop's polynomial (`smo_loop_at`'s
    factors multiplied out) are not to be trusted here, where the observer's modes lie within 1e-6 of
    z = 1 (np.roots finds |z| = 4.87 where the poles are at 1.0046, as a run confirms)."""
    T, smo, p = config.T, config.master.smo, config.master.pid
    phi, gamma, a, s12 = _smo_parts(config)
    N = config.master_setup.model_delay_ticks
    R = N + delta
    M = max(N, R, 1)
    U, XI = 2, 2 + M  # u(k - j) at U + j - 1 for j = 1..M
    UO, SG, IN, EP, F = XI + 2, XI + 3, XI + 4, XI + 5, XI + 6
    n = F + (2 if delta else 0)
    p22, b0 = phi[1, 1], -gamma[0] * phi[1, 1] + phi[0, 1] * gamma[1]  # theta/u's numerator: g1 z + b0

    def row() -> np.ndarray:
        return np.zeros(n)

    theta_hat = row()  # theta_m(k) + (Phi^N xi)_theta
    theta_hat[0], theta_hat[XI], theta_hat[XI + 1] = 1.0, 1.0, s12
    eps = -theta_hat  # r = 0
    integral = T * eps
    integral[IN] += 1.0
    u = p.kp * eps + p.ki * integral + p.kd / T * eps
    u[EP] -= p.kd / T
    e_theta, e_omega = row(), row()  # e = eta - xi
    e_theta[XI], e_omega[XI + 1] = -1.0, -1.0
    if delta:  # eta = sign ((g1 z + b0) / z f, g2 (z - 1) / z f), f = v / (z - p22)
        sign = -1.0 if delta > 0 else 1.0
        e_theta[F], e_theta[F + 1] = sign * gamma[0], sign * b0
        e_omega[F], e_omega[F + 1] = sign * gamma[1], -sign * gamma[1]
    sigma = smo.c * e_theta + e_omega  # eq. 18
    u_o = (1.0 + smo.d * T) / T * sigma
    u_o[UO] += 1.0
    u_o[SG] -= 1.0 / T
    A = np.zeros((n, n))
    A[0:2, 0:2] = phi
    A[0:2] += np.outer(gamma, u)
    A[U] = u
    for j in range(1, M):
        A[U + j, U + j - 1] = 1.0
    A[XI : XI + 2, XI : XI + 2] = phi
    A[XI : XI + 2] += np.outer(gamma / a, u_o)
    A[UO], A[SG], A[IN], A[EP] = u_o, sigma, integral, eps
    if delta:
        v = row()  # the sum of u(k - j) for j from min(N, R) to max(N, R) - 1; u(k) itself is j = 0
        for j in range(min(N, R), max(N, R)):
            if j == 0:
                v += u
            else:
                v[U + j - 1] += 1.0
        A[F] = v
        A[F, F] += p22
        A[F + 1, F] = 1.0
    return A


def smo_loop_at(config: Config, delta: int) -> Callable[[np.ndarray], np.ndarray]:
    """L(z) of the smo's loop broken at u, with its model N and the arm N + delta ticks behind:
    theta_hat = [P + W (z^-(N+delta) - z^-N)] u, W = (Phi^N P_x)_theta H q / (K_t/J + q H), q = c P +
    P_omega and H = ((1 + d T) z - 1) / (T (z - 1)) the reaching law of eq. 30; L = C (P + W (...)).
    At delta = 0 it is C P. Evaluated factor by factor: expanded into one polynomial, the observer's
    factor (roots within 1e-6 of z = 1) is lost to rounding near z = 1."""
    T, smo, m = config.T, config.master.smo, config.master
    phi, gamma, a, s12 = _smo_parts(config)
    N = config.master_setup.model_delay_ticks
    p_num, p_den = plant(config.plant.params, T)
    c_num, c_den = pid(m.pid.kp, m.pid.ki, m.pid.kd, T)

    def loop(z: np.ndarray) -> np.ndarray:
        P = np.polyval(p_num, z) / np.polyval(p_den, z)
        P_omega = gamma[1] / (z - phi[1, 1])
        q = smo.c * P + P_omega
        H = ((1.0 + smo.d * T) * z - 1.0) / (T * (z - 1.0))
        W = (P + s12 * P_omega) * H * q / (a + q * H)
        return np.polyval(c_num, z) / np.polyval(c_den, z) * (P + W * (z ** -(N + delta) - z ** -N))

    return loop


def dynamics(config: Config, settle_s: float | None = None) -> list[Dynamics]:
    """The scheme's dynamics outside its loops (the SP's internal model, the SMO's observer error);
    a mode slower than settle_s (default: the run's length) is flagged."""
    design = scheme_design(config.master.configuration)
    duration = config.run.duration_s if settle_s is None else settle_s
    return [make(config, duration) for make in design.dynamics] if design is not None else []


def _sp_loops(config: Config) -> list[Margins]:
    N, model = config.round_trip_ticks, config.master_setup.model_delay_ticks
    if model == N:
        return [_set_point(config)]
    return [Margins("set-point", f"C P_n (1 + z^-{N} - z^-{model}): the PID on the predictor's estimate, its model "
                                 f"{model} ticks against a real {N}",
                    *series(_pid(config), _model(config), mismatch_bracket(model, N - model)), config.T)]


def _sp_at(config: Config, delta: int) -> Margins:
    """The SP's set-point loop with the real round trip delta ticks longer than its model's."""
    model = config.master_setup.model_delay_ticks
    return Margins("", "", *series(_pid(config), _model(config), mismatch_bracket(model, delta)), config.T)


def _sp_model(config: Config, settle_s: float) -> Dynamics:
    return Dynamics("model", "the Smith predictor's internal model P_n: its poles (the arm's integrator at z = 1) "
                             "cancel out of the set-point loop but stay in the response to a disturbance at the "
                             "model's or the arm's input, which they integrate: a constant one makes the model's "
                             "angle ramp", np.roots(_model(config)[1]), config.T, settle_s)


def _asp_loops(config: Config) -> list[Margins]:
    m, N = config.master, config.round_trip_ticks
    return [_set_point(config),
            Margins("disturbance", f"M P_n z^-{N}: the ASP's M (kPM {m.asp.kpm:g}, kDM {m.asp.kdm:g}) around the "
                                   "round trip", *series(_m(config), _model(config), delay(N)), config.T)]


def _m(config: Config) -> tuple[Poly, Poly]:
    """M: the ASP's PD on the model's error."""
    return pd(config.master.asp.kpm, config.master.asp.kdm, config.T)


def _asp_at(config: Config, delta: int) -> Margins:
    """The ASP's disturbance loop with the real round trip delta ticks longer than its model's."""
    N = config.master_setup.model_delay_ticks
    return Margins("", "", *series(_m(config), _model(config), delay(N + delta)), config.T)


def _smo_loops(config: Config) -> list[Margins]:
    N, model = config.round_trip_ticks, config.master_setup.model_delay_ticks
    if model == N:
        return [_set_point(config)]
    at = _smo_at(config, N - model)
    return [Margins("set-point", f"C (P_n + W (z^-{N} - z^-{model})): the PID on the SMO's estimate, its model "
                                 f"{model} ticks against a real {N}", ONE, ONE, config.T,
                    closed_loop=at.closed_loop, loop_at=at.loop_at)]


def _smo_at(config: Config, delta: int) -> Margins:
    """The SMO's set-point loop through an observer whose model delay is delta ticks short."""
    return Margins("", "", ONE, ONE, config.T, closed_loop=smo_closed_loop(config, delta),
                   loop_at=smo_loop_at(config, delta))


def _smo_observer(config: Config, settle_s: float) -> Dynamics:
    smo = config.master.smo
    return Dynamics("observer", f"the SMO's observer error (c {smo.c:g}, d {smo.d:g}): how fast x_hat forgets an "
                                "initial error", np.linalg.eigvals(smo_observer_error(config)), config.T, settle_s)


def _cdob_loops(config: Config) -> list[Margins]:
    T, N, g = config.T, config.round_trip_ticks, config.master.cdob.g
    a = math.exp(-g * T)
    # theta_hat = (F + (1 - F) z^-N) P u, F = (1 - a) z / (z - a): over (z - a) z^N.
    bracket_num = np.polyadd(np.concatenate([[1 - a], np.zeros(N + 1)]), a * np.array([1.0, -1.0]))
    bracket_den = np.polymul([1.0, -a], delay(N)[1])
    return [Margins("cdob", f"C P_n (F + (1 - F) z^-{N}): the PID on the CDOB's estimate (g {g:g} rad/s)",
                    *series(_pid(config), _model(config), (bracket_num, bracket_den)), T)]


def _pid_loops(config: Config) -> list[Margins]:
    N = config.round_trip_ticks
    return [Margins("delayed", f"C P_n z^-{N}: the PID on feedback {N} ticks old",
                    *series(_pid(config), _model(config), delay(N)), config.T)]


@dataclass(frozen=True)
class SchemeDesign:
    """What `telemu design` analyses of one scheme; master/schemes.py's entry for the scheme names it
    (`Scheme.design`), so a scheme says in one place what it is and how it is analysed."""

    loops: Callable[[Config], list[Margins]]
    """Its loops around the delay, built as it runs (the slave's MTC is every scheme's: added to them)."""
    mismatch: Callable[[Config, int], Margins] | None = None
    """The loop a model delay delta ticks short of the real round trip changes, at delta; None for a
    scheme with no model delay."""
    mismatch_loop: str = ""
    mismatch_how: str = ""
    mismatch_is_delay: bool = False
    """The mismatch only adds pure delay to that loop: above 0 its range is the loop's delay margin."""
    dynamics: tuple[Callable[[Config, float], Dynamics], ...] = ()
    """Its parts that are no loop around the delay but can fail to settle."""
    adaptive: Callable[[int, int, Mismatch | None], AdaptiveChoices] | None = None
    """What each round trip the adaptive regulator can choose does to its loops."""
    not_analysed: str = ""


SP = SchemeDesign(_sp_loops, _sp_at, "sp set-point",
                  "C P_n (1 + z^-(N+delta) - z^-N): the set-point loop, the closed loop's poles at each delta",
                  dynamics=(_sp_model,), adaptive=_every_choice)
ASP = SchemeDesign(_asp_loops, _asp_at, "asp disturbance",
                   "M P_n z^-(N+delta): the disturbance loop (the set-point loop runs on the model alone); above 0 "
                   "the delay margin of the loop at delta = 0, below it the poles at each delta",
                   mismatch_is_delay=True, adaptive=_choices_within_the_mismatch)
SMO = SchemeDesign(_smo_loops, _smo_at, "smo set-point",
                   "C (P_n + W (z^-(N+delta) - z^-N)): the set-point loop through the observer, which no longer "
                   "matches the feedback; the poles at each delta are the eigenvalues of its state-space closed loop",
                   dynamics=(_smo_observer,))
CDOB = SchemeDesign(_cdob_loops)
PID = SchemeDesign(_pid_loops)
WAVE = SchemeDesign(lambda config: [], not_analysed=(
    "wave variables are passive at any constant delay; their loop is not a linear one this analysis covers "
    "(docs/controllers.md)"))
PLUGIN_NOT_ANALYSED = "a plugin's own loop is not analysed"


def scheme_design(configuration: str) -> SchemeDesign | None:
    """The SchemeDesign master/schemes.py names for a built-in scheme; None for a plugin."""
    from telemu.master.schemes import SCHEMES

    scheme = SCHEMES.get(configuration)
    if scheme is None:
        return None
    module, _, name = scheme.design.partition(":")
    design = getattr(importlib.import_module(module), name)
    assert isinstance(design, SchemeDesign), scheme.design
    return design


@dataclass
class Report:
    """What `telemu design` says of a config: every loop analysed, what is not, and eq. 11's M gains."""

    name: str
    """The config as the user named it."""
    T: float
    round_trip_ticks: int
    ns: float
    loops: list[Margins]
    dynamics: list[Dynamics]
    mismatch: Mismatch | None
    adaptive: AdaptiveChoices | None
    not_analysed: str
    eq11: tuple[float, float]
    """(kPM, kDM) of eq. 11 for N_s = ns at this round trip."""
    settle: str = ""
    """What a slow mode is judged against: "the run's 30 s", or "--settle 5 s"."""

    @property
    def unstable(self) -> list[Margins]:
        return [m for m in self.loops if not m.stable]

    def table(self) -> dict[str, object]:
        """The whole report, JSON-ready (`telemu design --json`)."""
        kpm, kdm = self.eq11
        return {"config": self.name, "T_s": self.T, "round_trip_ticks": self.round_trip_ticks,
                "loops": [m.table() for m in self.loops], "dynamics": [d.table() for d in self.dynamics],
                "mismatch": self.mismatch.table() if self.mismatch is not None else None,
                "adaptive": self.adaptive.table() if self.adaptive is not None else None,
                "not_analysed": self.not_analysed or None, "eq11": {"ns": self.ns, "kpm": kpm, "kdm": kdm}}


def report(config: Config, name: str, ns: float, settle_s: float | None = None) -> Report:
    """Analyse every loop of `config` (named `name`), and eq. 11's gains for N_s = ns; a mode outside
    the loops slower than settle_s (default: the run's length) is flagged."""
    _analysable_round_trip(config)  # before anything is computed
    round_trip = config.round_trip_ticks
    mm = mismatch(config)
    settle = f"the run's {config.run.duration_s:g} s" if settle_s is None else f"--settle {settle_s:g} s"
    design = scheme_design(config.master.configuration)
    return Report(name, config.T, round_trip, ns, loops(config), dynamics(config, settle_s), mm,
                  adaptive_choices(config, mm), design.not_analysed if design is not None else PLUGIN_NOT_ANALYSED,
                  eq11_gains(config.plant.params, round_trip * config.T, ns), settle)


def nyquist(config: Config, path, ns: float = 1.5, analysed: list[Margins] | None = None) -> None:
    """The paper's figure 4: the loop around the delay (the ASP's M P e^-jwL, or the PID's C P e^-jwL)
    in the complex plane, with -1, the unit circle and the N_s circle of radius 1/N_s around -1;
    for the ASP with the config's gains and with eq. 11's for N_s. `analysed`: `loops(config)`,
    if already computed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = np.logspace(-2, math.log10(math.pi / config.T * 0.999), 60_000)
    analysed = loops(config) if analysed is None else analysed
    curves = [(m.name, m) for m in analysed if m.name in ("disturbance", "delayed")]
    if config.master.configuration == "asp":
        kpm, kdm = eq11_gains(config.plant.params, config.round_trip_ticks * config.T, ns)
        M = pd(kpm, kdm, config.T)
        curves.append((f"eq. 11, N_s = {ns:g}", analyse(Margins(
            "eq11", "", *series(M, plant(config.plant.params, config.T), delay(config.round_trip_ticks)),
            config.T))))
    fig, ax = plt.subplots(figsize=(7, 6.5))
    circle = np.exp(1j * np.linspace(0, 2 * math.pi, 400))
    ax.plot(circle.real, circle.imag, ":", color="0.6", lw=0.8, label="unit circle")
    ax.plot(-1 + circle.real / ns, circle.imag / ns, "--", color="tab:red", lw=0.8,
            label=f"1/N_s around -1 (N_s = {ns:g})")
    ax.plot([-1], [0], "+", color="tab:red", ms=12, mew=2)
    for label, m in curves:
        L = m.response(w)
        name = label if label.startswith("eq.") else f"{m.name}: {m.what.split(':')[0]}"
        verdict = "stable" if m.stable else "UNSTABLE"
        ax.plot(L.real, L.imag, lw=1.0, label=f"{name} (GM {m.gain_margin:.3g}, {verdict})")
    ax.set_xlim(-3, 1.5)
    ax.set_ylim(-2.5, 2.0)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.85", lw=0.6)
    ax.axvline(0, color="0.85", lw=0.6)
    ax.set_xlabel(r"Re $L(e^{j\omega T})$")
    ax.set_ylabel(r"Im $L(e^{j\omega T})$")
    ax.set_title(f"{config.master.configuration}: the loop around the round-trip delay "
                 f"({config.round_trip_ticks} ticks), with the exact " + r"$e^{-j\omega L}$", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    write_figure(fig, path)
