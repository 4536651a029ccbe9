//! Excitation trajectories and simulated identification datasets.
//!
//! # Excitation trajectory
//!
//! Every joint follows a finite Fourier series (Swevers, Ganseman, Tükel, De Schutter and
//! Van Brussel, "Optimal robot excitation and identification", IEEE T-RA 13(5), 1997):
//!
//! ```text
//! q_i(t)   = q_i0 + Σ_{l=1..L} (a_il/(ω_f l)) sin(ω_f l t) - (b_il/(ω_f l)) cos(ω_f l t)
//! qd_i(t)  =        Σ_{l=1..L} a_il cos(ω_f l t) + b_il sin(ω_f l t)
//! qdd_i(t) =        Σ_{l=1..L} ω_f l (b_il cos(ω_f l t) - a_il sin(ω_f l t))
//! ```
//!
//! so `qd` and `qdd` are the exact derivatives of `q`.
//!
//! **Base frequency.** The record lasts `T = samples · period` and holds an integer number
//! `cycles` of base periods: `ω_f = 2π · cycles / T`, so the sampled excitation is exactly
//! periodic over the record. Joint 1 uses `cycles`; joint j > 1 uses the (j-1)-th prime below
//! `cycles` (or `cycles` itself when there are too few), so that the joints' cycle counts have
//! no common divisor and the *joint vector* repeats only after the whole record. A single base
//! frequency for all joints would make the state at `t` and `t + T / cycles` identical, and a
//! random training/test split of such a record would test on copies of training samples. By default `cycles = max(1, samples / (8 L))` (integer division),
//! which puts the highest harmonic `L · cycles / T` at or below a quarter of the Nyquist
//! frequency `1 / (2 period)` (at least 8 samples per period of the fastest harmonic). For the
//! defaults (2000 samples at 0.25 s, a 500 s record, L = 5) that is 50 cycles of 10 s: a 0.1 Hz
//! base frequency and harmonics up to 0.5 Hz, as in Swevers et al., against a Nyquist
//! frequency of 2 Hz. An explicit `cycles` must keep the highest harmonic strictly below
//! Nyquist (`2 · L · cycles < samples`).
//!
//! **Coefficients and scaling.** All `a_il`, `b_il` are drawn uniformly from `[-1, 1)` (joint
//! by joint, harmonic by harmonic, `a` before `b`), then each joint's series is scaled by the
//! largest factor `s_i` and offset by `q_i0` such that, with the safety factor `κ`
//! ([`SimulationConfig::safety`], default 0.9) and `lo = q_min + margin`, `hi = q_max - margin`:
//!
//! * `q_i(t)` stays within `c ± κ (hi - lo)/2` around the centre `c = (lo + hi)/2`;
//! * `|qd_i(t)| ≤ κ qd_max` and `|qdd_i(t)| ≤ κ qdd_max` where those limits are given.
//!
//! The extrema are taken on a dense grid over one base period (256 L points) and then
//! enlarged by the interpolation bound `max|f''| δ²/8` (grid step `δ`; `max|f''|` bounded by
//! `Σ_l |c_l| (ω_f l)^k`), so the bounds hold for the continuous trajectory, not only at the
//! samples; the binding limit is reached up to that small slack times `κ`.
//!
//! # Simulated dataset
//!
//! [`simulate`] samples the trajectory at `t = 0, period, 2·period, ...`, computes the torques
//! from the noise-free state with the caller's closure, then adds Gaussian noise (Box–Muller)
//! to the torques (σ = `noise_tau`) and to the *recorded* positions (σ = `noise_q`); the
//! recorded `qd`/`qdd` are the analytic noise-free ones ([`DerivativeSource::Analytic`]) unless
//! [`SimulationConfig::estimate_derivatives`] asks for finite-difference estimates from the
//! recorded (noisy) positions, as a real logger would provide. All random draws come from one
//! `ChaCha8Rng` seeded with [`SimulationConfig::seed`], in a fixed order: the coefficients
//! first, then for each sample the torque noise of joints 1..N followed by the position noise
//! of joints 1..N. Noise is drawn even when a σ is zero (and then not added), so one seed
//! always gives the same excitation and the same noise realisations.

use std::f64::consts::TAU;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Dataset, DatasetError, DerivativeSource, Location, MIN_SAMPLES, Parts};

/// Per-joint limits the excitation must respect (built by the caller from the robot).
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationLimits {
    q_min: Vec<f64>,
    q_max: Vec<f64>,
    qd_max: Option<Vec<f64>>,
    qdd_max: Option<Vec<f64>>,
}

fn invalid_limits(joint: Option<usize>, reason: impl Into<String>) -> DatasetError {
    DatasetError::InvalidLimits {
        joint,
        reason: reason.into(),
    }
}

impl ExcitationLimits {
    /// Position limits `q_min < q_max` (rad) per joint, and optional velocity (rad/s) and
    /// acceleration (rad/s²) limits, each `> 0`. All finite, all of the same length ≥ 1.
    pub fn new(
        q_min: Vec<f64>,
        q_max: Vec<f64>,
        qd_max: Option<Vec<f64>>,
        qdd_max: Option<Vec<f64>>,
    ) -> Result<Self, DatasetError> {
        let n = q_min.len();
        if n == 0 {
            return Err(invalid_limits(None, "no joints"));
        }
        let lengths = [
            ("q_max", Some(q_max.len())),
            ("qd_max", qd_max.as_ref().map(Vec::len)),
            ("qdd_max", qdd_max.as_ref().map(Vec::len)),
        ];
        for (name, len) in lengths {
            if let Some(len) = len.filter(|&len| len != n) {
                return Err(invalid_limits(
                    None,
                    format!("{name} has {len} values but q_min has {n}"),
                ));
            }
        }
        for j in 0..n {
            let (lo, hi) = (q_min[j], q_max[j]);
            if !lo.is_finite() || !hi.is_finite() || lo >= hi {
                return Err(invalid_limits(
                    Some(j),
                    format!("position limits [{lo}, {hi}] must be finite with q_min < q_max"),
                ));
            }
            for (name, limits) in [("qd_max", &qd_max), ("qdd_max", &qdd_max)] {
                if let Some(v) = limits.as_ref().map(|l| l[j])
                    && !(v.is_finite() && v > 0.0)
                {
                    return Err(invalid_limits(
                        Some(j),
                        format!("{name} = {v} must be finite and positive"),
                    ));
                }
            }
        }
        Ok(ExcitationLimits {
            q_min,
            q_max,
            qd_max,
            qdd_max,
        })
    }

    /// Number of joints.
    pub fn joints(&self) -> usize {
        self.q_min.len()
    }

    /// Lower position limits (rad).
    pub fn q_min(&self) -> &[f64] {
        &self.q_min
    }

    /// Upper position limits (rad).
    pub fn q_max(&self) -> &[f64] {
        &self.q_max
    }

    /// Velocity limits (rad/s), if any.
    pub fn qd_max(&self) -> Option<&[f64]> {
        self.qd_max.as_deref()
    }

    /// Acceleration limits (rad/s²), if any.
    pub fn qdd_max(&self) -> Option<&[f64]> {
        self.qdd_max.as_deref()
    }
}

/// Settings of [`simulate`] and [`ExcitationTrajectory::generate`]; checked by
/// [`SimulationConfig::validate`] (which both call).
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationConfig {
    /// Number of samples (≥ [`MIN_SAMPLES`]); default 2000.
    pub samples: usize,
    /// Sampling period (s, finite, > 0); default 0.25.
    pub period: f64,
    /// Harmonics `L` per joint (≥ 1); default 5.
    pub harmonics: usize,
    /// Base periods in the record; `None` (default) for `max(1, samples / (8 L))` (see the
    /// module documentation). With `Some`, `2 · L · cycles < samples` is required.
    pub cycles: Option<usize>,
    /// Torque noise σ (N·m, finite, ≥ 0); default 0.
    pub noise_tau: f64,
    /// Position noise σ on the recorded positions (rad, finite, ≥ 0); default 0.
    pub noise_q: f64,
    /// Seed of the random generator; default 0.
    pub seed: u64,
    /// Safety factor `κ` in (0, 1] applied to every limit; default 0.9.
    pub safety: f64,
    /// Distance (rad, finite, ≥ 0) kept from each position limit before the safety factor
    /// applies; default 0.
    pub margin: f64,
    /// Record finite-difference estimates of `qd`/`qdd` from the recorded positions instead
    /// of the analytic values; default `false`.
    pub estimate_derivatives: bool,
    /// Base period of the excitation in seconds instead of a cycle count: joint 1's base
    /// period, the other joints' in the ratios of the default cycle counts (50, 47, 43, 41,
    /// 37, 31, ...: `50 / c_j` times longer), whatever the record's length; so a 10 s record at
    /// 250 Hz with `base_period = 10` moves every joint through its range. `None` (default):
    /// `cycles` whole periods in the record. Needs `2 · harmonics · period < base_period` (the
    /// highest harmonic below Nyquist) and no `cycles`.
    pub base_period: Option<f64>,
    /// With [`estimate_derivatives`](Self::estimate_derivatives): half-width `h` (samples) of a
    /// Savitzky-Golay estimate, a least-squares quadratic fitted to the `2h + 1` recorded
    /// positions around each sample (shifted inward at the ends) giving `qd` and `qdd`, as a
    /// logger's filtered differentiation would. 0 (default): the dataset's three-point finite
    /// differences applied to the raw positions.
    pub derivative_window: usize,
    /// Unmodelled Stribeck friction (N·m, finite, ≥ 0; default 0): every joint's torque gets
    /// `stribeck · exp(-(qd / stribeck_velocity)²) · sign(qd)` on top of the model's, the
    /// break-away excess over Coulomb friction at low speed that no identified model here has.
    pub stribeck: f64,
    /// Velocity (rad/s, finite, > 0; default 0.05) over which the Stribeck excess decays.
    pub stribeck_velocity: f64,
    /// A production-like log instead of the Fourier excitation (default `None`).
    pub cycle: Option<CycleConfig>,
}

/// A production-like log: the robot repeats a cycle of cubic moves between a few taught points
/// with dwells, each visit off by a small random jitter ([`SimulationConfig::cycle`]).
///
/// The taught points are drawn uniformly inside the (margin- and safety-reduced) position
/// range; each move's duration uniformly in `[move_min, move_max]` s, lengthened when needed
/// so its peak velocity `1.5 |Δ| / T` and acceleration `6 |Δ| / T²` stay within the safety
/// factor times the ratings; each dwell uniformly in `[dwell_min, dwell_max]` s; each visit's
/// target is the taught point plus Gaussian jitter (σ = `jitter` rad per joint, clamped to the
/// range). Derivatives are exact (or estimated as configured). Random draws come from the
/// seeded generator in a fixed order: points, then per visit the jitter of every joint, the
/// move's duration and the dwell's, then the noise as for the Fourier excitation.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleConfig {
    /// Taught points (≥ 2); default 4.
    pub points: usize,
    /// Shortest move, s (finite, > 0); default 1.5.
    pub move_min: f64,
    /// Longest move, s (≥ `move_min`); default 2.5.
    pub move_max: f64,
    /// Shortest dwell, s (finite, ≥ 0); default 0.2.
    pub dwell_min: f64,
    /// Longest dwell, s (≥ `dwell_min`); default 1.0.
    pub dwell_max: f64,
    /// Per-visit jitter σ, rad (finite, ≥ 0); default 0.03.
    pub jitter: f64,
}

impl Default for CycleConfig {
    fn default() -> Self {
        Self {
            points: 4,
            move_min: 1.5,
            move_max: 2.5,
            dwell_min: 0.2,
            dwell_max: 1.0,
            jitter: 0.03,
        }
    }
}

/// Default cycle counts whose ratios set the joints' base periods with
/// [`SimulationConfig::base_period`].
const BASE_PERIOD_CYCLES: usize = 50;

impl Default for SimulationConfig {
    fn default() -> Self {
        SimulationConfig {
            samples: 2000,
            period: 0.25,
            harmonics: 5,
            cycles: None,
            noise_tau: 0.0,
            noise_q: 0.0,
            seed: 0,
            safety: 0.9,
            margin: 0.0,
            estimate_derivatives: false,
            base_period: None,
            derivative_window: 0,
            stribeck: 0.0,
            stribeck_velocity: 0.05,
            cycle: None,
        }
    }
}

fn invalid_config(field: &'static str, value: impl ToString, reason: &str) -> DatasetError {
    DatasetError::InvalidConfig {
        field,
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

impl SimulationConfig {
    /// Checks every setting (see the field documentation).
    pub fn validate(&self) -> Result<(), DatasetError> {
        if self.samples < MIN_SAMPLES {
            return Err(invalid_config(
                "samples",
                self.samples,
                &format!("at least {MIN_SAMPLES} are required"),
            ));
        }
        if !(self.period.is_finite() && self.period > 0.0) {
            return Err(invalid_config(
                "period",
                self.period,
                "must be finite and positive",
            ));
        }
        if !(self.samples as f64 * self.period).is_finite() {
            return Err(invalid_config(
                "period",
                self.period,
                "the record length overflows",
            ));
        }
        if self.harmonics == 0 {
            return Err(invalid_config(
                "harmonics",
                0,
                "at least one harmonic is required",
            ));
        }
        if let Some(cycles) = self.cycles
            && cycles == 0
        {
            return Err(invalid_config(
                "cycles",
                0,
                "at least one cycle is required",
            ));
        }
        if let Some(bp) = self.base_period {
            if self.cycles.is_some() {
                return Err(invalid_config(
                    "cycles",
                    self.cycles(),
                    "give either cycles or base_period, not both",
                ));
            }
            if !(bp.is_finite() && bp > 0.0) {
                return Err(invalid_config(
                    "base_period",
                    bp,
                    "must be finite and positive",
                ));
            }
            // The fastest joint has joint 1's base period: its highest harmonic must stay below
            // Nyquist.
            if 2.0 * self.harmonics as f64 * self.period >= bp {
                return Err(invalid_config(
                    "base_period",
                    bp,
                    &format!(
                        "the highest harmonic ({} / base_period) must stay below the Nyquist \
                         frequency (2 · harmonics · period < base_period)",
                        self.harmonics
                    ),
                ));
            }
        }
        if self.base_period.is_none() {
            let cycles = self.cycles();
            if self
                .harmonics
                .checked_mul(cycles)
                .and_then(|x| x.checked_mul(2))
                .is_none_or(|x| x >= self.samples)
            {
                return Err(invalid_config(
                    if self.cycles.is_some() {
                        "cycles"
                    } else {
                        "harmonics"
                    },
                    if self.cycles.is_some() {
                        cycles
                    } else {
                        self.harmonics
                    },
                    &format!(
                        "the highest harmonic ({} × {cycles} cycles in {} samples) must stay below the \
                     Nyquist frequency (2 · harmonics · cycles < samples)",
                        self.harmonics, self.samples
                    ),
                ));
            }
        }
        for (field, sigma) in [
            ("noise_tau", self.noise_tau),
            ("noise_q", self.noise_q),
            ("stribeck", self.stribeck),
        ] {
            if !(sigma.is_finite() && sigma >= 0.0) {
                return Err(invalid_config(
                    field,
                    sigma,
                    "must be finite and non-negative",
                ));
            }
        }
        if !(self.safety > 0.0 && self.safety <= 1.0) {
            return Err(invalid_config("safety", self.safety, "must be in (0, 1]"));
        }
        if !(self.margin.is_finite() && self.margin >= 0.0) {
            return Err(invalid_config(
                "margin",
                self.margin,
                "must be finite and non-negative",
            ));
        }
        if !(self.stribeck_velocity.is_finite() && self.stribeck_velocity > 0.0) {
            return Err(invalid_config(
                "stribeck_velocity",
                self.stribeck_velocity,
                "must be finite and positive",
            ));
        }
        if self.derivative_window > 0
            && self
                .derivative_window
                .checked_mul(2)
                .and_then(|w| w.checked_add(1))
                .is_none_or(|w| w > self.samples)
        {
            return Err(invalid_config(
                "derivative_window",
                self.derivative_window,
                "the window (2 h + 1 samples) must not exceed the record",
            ));
        }
        if let Some(c) = &self.cycle {
            if c.points < 2 {
                return Err(invalid_config(
                    "cycle_points",
                    c.points,
                    "at least two taught points are needed",
                ));
            }
            if c.points > self.samples {
                return Err(invalid_config(
                    "cycle_points",
                    c.points,
                    "more taught points than samples: most would never be visited",
                ));
            }
            if !(c.move_min.is_finite() && c.move_min > 0.0) {
                return Err(invalid_config(
                    "cycle_move_min",
                    c.move_min,
                    "must be finite and positive",
                ));
            }
            if !(c.move_max.is_finite() && c.move_max >= c.move_min) {
                return Err(invalid_config(
                    "cycle_move_max",
                    c.move_max,
                    "must be finite and at least the shortest move",
                ));
            }
            if !(c.dwell_min.is_finite() && c.dwell_min >= 0.0) {
                return Err(invalid_config(
                    "cycle_dwell_min",
                    c.dwell_min,
                    "must be finite and non-negative",
                ));
            }
            if !(c.dwell_max.is_finite() && c.dwell_max >= c.dwell_min) {
                return Err(invalid_config(
                    "cycle_dwell_max",
                    c.dwell_max,
                    "must be finite and at least the shortest dwell",
                ));
            }
            if !(c.jitter.is_finite() && c.jitter >= 0.0) {
                return Err(invalid_config(
                    "cycle_jitter",
                    c.jitter,
                    "must be finite and non-negative",
                ));
            }
        }
        Ok(())
    }

    /// The number of base periods in the record (explicit or default).
    pub fn cycles(&self) -> usize {
        self.cycles
            .unwrap_or_else(|| (self.samples / 8usize.saturating_mul(self.harmonics.max(1))).max(1))
    }

    /// Base angular frequency `ω_f = 2π · cycles / (samples · period)` (rad/s) of joint 1.
    pub fn base_angular_frequency(&self) -> f64 {
        TAU * self.cycles() as f64 / (self.samples as f64 * self.period)
    }

    /// Cycle count per joint: `cycles`, then the primes below it in descending order (then
    /// `cycles` again when those run out), so the counts have no common divisor.
    pub fn joint_cycles(&self, joints: usize) -> Vec<usize> {
        self.joint_cycles_for(self.cycles(), joints)
    }

    fn joint_cycles_for(&self, c: usize, joints: usize) -> Vec<usize> {
        let is_prime = |m: usize| {
            m >= 2
                && (2..)
                    .take_while(|d| d * d <= m)
                    .all(|d| !m.is_multiple_of(d))
        };
        let mut primes = (2..c).rev().filter(|&m| is_prime(m));
        (0..joints)
            .map(|j| {
                if j == 0 {
                    c
                } else {
                    primes.next().unwrap_or(c)
                }
            })
            .collect()
    }

    /// Base angular frequency per joint (rad/s), from [`joint_cycles`](Self::joint_cycles).
    pub fn joint_angular_frequencies(&self, joints: usize) -> Vec<f64> {
        if let Some(bp) = self.base_period {
            return self
                .joint_cycles_for(BASE_PERIOD_CYCLES, joints)
                .into_iter()
                .map(|c| TAU / bp * c as f64 / BASE_PERIOD_CYCLES as f64)
                .collect();
        }
        let record = self.samples as f64 * self.period;
        self.joint_cycles(joints)
            .into_iter()
            .map(|c| TAU * c as f64 / record)
            .collect()
    }
}

/// A finite-Fourier-series excitation trajectory (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationTrajectory {
    /// Base angular frequency per joint.
    omega: Vec<f64>,
    harmonics: usize,
    offsets: Vec<f64>,
    /// joints × harmonics, row-major.
    a: Vec<f64>,
    /// joints × harmonics, row-major.
    b: Vec<f64>,
}

/// Extremes of one joint's unscaled series (offset 0), valid for the continuous trajectory.
struct SeriesBounds {
    /// Centre of the position range.
    mid: f64,
    /// Half-width of the position range.
    half_range: f64,
    /// Bound on |qd|.
    qd: f64,
    /// Bound on |qdd|.
    qdd: f64,
}

impl ExcitationTrajectory {
    /// A trajectory from explicit coefficients: base angular frequency `omega` (rad/s, finite
    /// and positive), one offset `q_i0` per joint, and `a`, `b` as joints × harmonics
    /// row-major (`a.len() == b.len() == offsets.len() · L`, L ≥ 1), all finite.
    pub fn from_coefficients(
        omega: f64,
        offsets: Vec<f64>,
        a: Vec<f64>,
        b: Vec<f64>,
    ) -> Result<Self, DatasetError> {
        let omegas = vec![omega; offsets.len()];
        Self::from_joint_coefficients(omegas, offsets, a, b)
    }

    /// Like [`from_coefficients`](Self::from_coefficients) with a base angular frequency per
    /// joint.
    pub fn from_joint_coefficients(
        omega: Vec<f64>,
        offsets: Vec<f64>,
        a: Vec<f64>,
        b: Vec<f64>,
    ) -> Result<Self, DatasetError> {
        let n = offsets.len();
        if omega.len() != n {
            return Err(invalid_limits(
                None,
                format!("{} base frequencies for {n} joints", omega.len()),
            ));
        }
        if let Some(w) = omega.iter().find(|w| !(w.is_finite() && **w > 0.0)) {
            return Err(invalid_limits(
                None,
                format!("base frequency {w} must be finite and positive"),
            ));
        }
        if n == 0 || a.is_empty() || !a.len().is_multiple_of(n) || b.len() != a.len() {
            return Err(invalid_limits(
                None,
                format!(
                    "coefficients must be joints × harmonics: {n} offsets, {} a, {} b",
                    a.len(),
                    b.len()
                ),
            ));
        }
        if let Some(k) = offsets
            .iter()
            .chain(&a)
            .chain(&b)
            .position(|v| !v.is_finite())
        {
            let j = if k < n {
                k
            } else {
                ((k - n) % a.len()) / (a.len() / n)
            };
            return Err(invalid_limits(Some(j), "coefficients must be finite"));
        }
        Ok(ExcitationTrajectory {
            omega,
            harmonics: a.len() / n,
            offsets,
            a,
            b,
        })
    }

    /// Random coefficients from `config.seed`, scaled to `limits` (see the module
    /// documentation). [`simulate`] uses the same trajectory for the same limits and config.
    pub fn generate(
        limits: &ExcitationLimits,
        config: &SimulationConfig,
    ) -> Result<Self, DatasetError> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        Self::generate_with(limits, config, &mut rng)
    }

    /// [`generate`](Self::generate) drawing from `rng` (config already validated).
    fn generate_with(
        limits: &ExcitationLimits,
        config: &SimulationConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self, DatasetError> {
        let n = limits.joints();
        let l = config.harmonics;
        let omegas = config.joint_angular_frequencies(n);
        let mut a = Vec::with_capacity(n * l);
        let mut b = Vec::with_capacity(n * l);
        for _ in 0..n {
            for _ in 0..l {
                a.push(rng.random_range(-1.0..1.0));
                b.push(rng.random_range(-1.0..1.0));
            }
        }
        let mut offsets = vec![0.0; n];
        for j in 0..n {
            let lo = limits.q_min[j] + config.margin;
            let hi = limits.q_max[j] - config.margin;
            if lo >= hi {
                return Err(invalid_limits(
                    Some(j),
                    format!(
                        "the position range [{}, {}] is not wider than twice the margin {}",
                        limits.q_min[j], limits.q_max[j], config.margin
                    ),
                ));
            }
            let (aj, bj) = (&a[j * l..(j + 1) * l], &b[j * l..(j + 1) * l]);
            let bounds = series_bounds(omegas[j], aj, bj);
            let kappa = config.safety;
            let mut scale = kappa * 0.5 * (hi - lo) / bounds.half_range;
            if let Some(qd_max) = limits.qd_max() {
                scale = scale.min(kappa * qd_max[j] / bounds.qd);
            }
            if let Some(qdd_max) = limits.qdd_max() {
                scale = scale.min(kappa * qdd_max[j] / bounds.qdd);
            }
            if !(scale.is_finite() && scale > 0.0) {
                return Err(invalid_limits(
                    Some(j),
                    format!("degenerate excitation (scale factor {scale})"),
                ));
            }
            for v in a[j * l..(j + 1) * l]
                .iter_mut()
                .chain(&mut b[j * l..(j + 1) * l])
            {
                *v *= scale;
            }
            offsets[j] = 0.5 * (lo + hi) - scale * bounds.mid;
        }
        Self::from_joint_coefficients(omegas, offsets, a, b)
    }

    /// Number of joints.
    pub fn joints(&self) -> usize {
        self.offsets.len()
    }

    /// Number of harmonics `L`.
    pub fn harmonics(&self) -> usize {
        self.harmonics
    }

    /// Joint 1's base angular frequency `ω_f` (rad/s).
    pub fn base_angular_frequency(&self) -> f64 {
        self.omega[0]
    }

    /// Base angular frequency of every joint (rad/s).
    pub fn joint_angular_frequencies(&self) -> &[f64] {
        &self.omega
    }

    /// Joint 1's base period `2π / ω_f` (s): that joint's motion is periodic with it.
    pub fn base_period(&self) -> f64 {
        TAU / self.omega[0]
    }

    /// The offsets `q_i0` (rad).
    pub fn offsets(&self) -> &[f64] {
        &self.offsets
    }

    /// Joint `j`'s coefficients `(a_j1..a_jL, b_j1..b_jL)` (rad/s). Panics if `j >= joints()`.
    pub fn coefficients(&self, j: usize) -> (&[f64], &[f64]) {
        let r = j * self.harmonics..(j + 1) * self.harmonics;
        (&self.a[r.clone()], &self.b[r])
    }

    /// Writes position, velocity and acceleration at time `t` into `q`, `qd`, `qdd`.
    ///
    /// # Panics
    ///
    /// If a slice's length differs from [`joints`](Self::joints).
    pub fn eval(&self, t: f64, q: &mut [f64], qd: &mut [f64], qdd: &mut [f64]) {
        let n = self.joints();
        assert!(
            q.len() == n && qd.len() == n && qdd.len() == n,
            "ExcitationTrajectory::eval: slices must have {n} elements"
        );
        for j in 0..n {
            let (aj, bj) = self.coefficients(j);
            let (mut p, mut v, mut acc) = (self.offsets[j], 0.0, 0.0);
            for (k, (&a, &b)) in aj.iter().zip(bj).enumerate() {
                let w = self.omega[j] * (k + 1) as f64;
                let (s, c) = (w * t).sin_cos();
                p += (a * s - b * c) / w;
                v += a * c + b * s;
                acc += w * (b * c - a * s);
            }
            q[j] = p;
            qd[j] = v;
            qdd[j] = acc;
        }
    }
}

/// Bounds of the unscaled series `Σ (a/w) sin(wt) - (b/w) cos(wt)` with `w = ω l`.
fn series_bounds(omega: f64, a: &[f64], b: &[f64]) -> SeriesBounds {
    let l = a.len();
    let points = 256 * l;
    let delta = TAU / omega / points as f64;
    let (mut p_min, mut p_max, mut v_max, mut acc_max) =
        (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
    for i in 0..points {
        let t = i as f64 * delta;
        let (mut p, mut v, mut acc) = (0.0, 0.0, 0.0);
        for (k, (&a, &b)) in a.iter().zip(b).enumerate() {
            let w = omega * (k + 1) as f64;
            let (s, c) = (w * t).sin_cos();
            p += (a * s - b * c) / w;
            v += a * c + b * s;
            acc += w * (b * c - a * s);
        }
        p_min = p_min.min(p);
        p_max = p_max.max(p);
        v_max = v_max.max(v.abs());
        acc_max = acc_max.max(acc.abs());
    }
    // |d^m/dt^m of harmonic l| ≤ r_l w^(m-1) with r_l = hypot(a, b): bounds on the second
    // derivative of q, qd and qdd give the slack of the grid extrema (max|f''| δ²/8).
    let derivative_bound = |m: i32| -> f64 {
        a.iter()
            .zip(b)
            .enumerate()
            .map(|(k, (&a, &b))| a.hypot(b) * (omega * (k + 1) as f64).powi(m - 1))
            .sum()
    };
    let slack = delta * delta / 8.0;
    SeriesBounds {
        mid: 0.5 * (p_max + p_min),
        half_range: 0.5 * (p_max - p_min) + derivative_bound(2) * slack,
        qd: v_max + derivative_bound(3) * slack,
        qdd: acc_max + derivative_bound(4) * slack,
    }
}

/// Standard normal draws by the Box–Muller transform; the second value of each pair is kept
/// for the next call.
#[derive(Default)]
struct Gaussian {
    spare: Option<f64>,
}

impl Gaussian {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // u1 in (0, 1] so that ln(u1) is finite.
        let u1 = 1.0 - rng.random::<f64>();
        let u2 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (TAU * u2).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

/// Simulates an identification dataset: the excitation of [`ExcitationTrajectory::generate`]
/// sampled at `t = k · period`, torques from `torque(q, qd, qdd, tau_out)` at the noise-free
/// state, then noise (see the module documentation).
///
/// The torque buffer is filled with NaN before each call, so a closure that leaves a joint
/// unwritten (or returns a non-finite torque) makes a [`DatasetError::NonFinite`] error naming
/// the sample and joint.
pub fn simulate<F>(
    limits: &ExcitationLimits,
    config: &SimulationConfig,
    mut torque: F,
) -> Result<Dataset, DatasetError>
where
    F: FnMut(&[f64], &[f64], &[f64], &mut [f64]),
{
    config.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let n = limits.joints();
    let m = config.samples;
    let t: Vec<f64> = (0..m).map(|k| k as f64 * config.period).collect();
    let (mut q, mut qd, mut qdd) = (vec![0.0; m * n], vec![0.0; m * n], vec![0.0; m * n]);
    match &config.cycle {
        None => {
            let trajectory = ExcitationTrajectory::generate_with(limits, config, &mut rng)?;
            for (k, &tk) in t.iter().enumerate() {
                let r = k * n..(k + 1) * n;
                trajectory.eval(
                    tk,
                    &mut q[r.clone()],
                    &mut qd[r.clone()],
                    &mut qdd[r.clone()],
                );
            }
        }
        Some(cycle) => {
            let moves = cycle_moves(limits, config, cycle, &mut rng)?;
            moves.sample(&t, &mut q, &mut qd, &mut qdd);
        }
    }
    let mut tau = vec![f64::NAN; m * n];
    for k in 0..m {
        let r = k * n..(k + 1) * n;
        torque(
            &q[r.clone()],
            &qd[r.clone()],
            &qdd[r.clone()],
            &mut tau[r.clone()],
        );
        if let Some(j) = tau[r].iter().position(|v| !v.is_finite()) {
            return Err(DatasetError::NonFinite {
                at: Location::Sample {
                    sample: k,
                    quantity: "tau",
                    joint: Some(j),
                },
                value: tau[k * n + j].to_string(),
            });
        }
        if config.stribeck > 0.0 {
            for j in 0..n {
                let v = qd[k * n + j];
                let sign = if v > 0.0 {
                    1.0
                } else if v < 0.0 {
                    -1.0
                } else {
                    0.0
                };
                tau[k * n + j] +=
                    config.stribeck * (-(v / config.stribeck_velocity).powi(2)).exp() * sign;
            }
        }
    }
    let mut gaussian = Gaussian::default();
    for k in 0..m {
        for (sigma, values) in [(config.noise_tau, &mut tau), (config.noise_q, &mut q)] {
            for v in &mut values[k * n..(k + 1) * n] {
                let z = gaussian.sample(&mut rng);
                if sigma > 0.0 {
                    *v += sigma * z;
                }
            }
        }
    }
    let (qd, qdd, source) = match (config.estimate_derivatives, config.derivative_window) {
        (false, _) => (Some(qd), Some(qdd), DerivativeSource::Analytic),
        (true, 0) => (None, None, DerivativeSource::Analytic),
        (true, h) => {
            let (qd, qdd) = savitzky_golay(&q, n, h, config.period);
            // What a logger's filtered differentiation writes: recorded columns.
            (Some(qd), Some(qdd), DerivativeSource::Measured)
        }
    };
    Dataset::build(
        Parts {
            joints: n,
            t,
            q,
            qd,
            qdd,
            tau,
        },
        source,
    )
}

/// `qd` and `qdd` from uniformly sampled positions (`n` joints, row-major, sampling period
/// `period`) by local least-squares quadratics over `2 h + 1` samples (the window shifted
/// inward at the ends of the record).
fn savitzky_golay(q: &[f64], n: usize, h: usize, period: f64) -> (Vec<f64>, Vec<f64>) {
    let m = q.len() / n;
    let w = (2 * h + 1).min(m);
    let (mut qd, mut qdd) = (vec![0.0; q.len()], vec![0.0; q.len()]);
    for i in 0..m {
        let start = i.saturating_sub(h).min(m - w);
        // Normal equations of a + b x + c x^2 with x = (k - i) period.
        let mut a = [[0.0f64; 3]; 3];
        let mut moments = Vec::with_capacity(w);
        for k in start..start + w {
            let x = (k as f64 - i as f64) * period;
            let p = [1.0, x, x * x];
            for r in 0..3 {
                for c in 0..3 {
                    a[r][c] += p[r] * p[c];
                }
            }
            moments.push(p);
        }
        let Some(inv) = invert3(&a) else { continue };
        for j in 0..n {
            let mut rhs = [0.0f64; 3];
            for (o, p) in moments.iter().enumerate() {
                let v = q[(start + o) * n + j];
                for r in 0..3 {
                    rhs[r] += p[r] * v;
                }
            }
            let coef = |r: usize| (0..3).map(|c| inv[r][c] * rhs[c]).sum::<f64>();
            qd[i * n + j] = coef(1);
            qdd[i * n + j] = 2.0 * coef(2);
        }
    }
    (qd, qdd)
}

fn invert3(a: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    if !(det.is_finite() && det.abs() > 0.0) {
        return None;
    }
    let mut inv = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            let (r1, r2) = ((c + 1) % 3, (c + 2) % 3);
            let (c1, c2) = ((r + 1) % 3, (r + 2) % 3);
            inv[r][c] = (a[r1][c1] * a[r2][c2] - a[r1][c2] * a[r2][c1]) / det;
        }
    }
    Some(inv)
}

/// One piece of a production-like log: a cubic move from `from` by `delta` over `duration`
/// seconds starting at `start`, then a dwell until the next piece starts.
#[derive(Debug, Clone)]
struct Move {
    start: f64,
    duration: f64,
    from: Vec<f64>,
    delta: Vec<f64>,
}

/// The moves of a production-like log, in time order.
#[derive(Debug, Clone)]
struct CycleMoves {
    /// The position before the first move.
    home: Vec<f64>,
    moves: Vec<Move>,
}

impl CycleMoves {
    fn sample(&self, t: &[f64], q: &mut [f64], qd: &mut [f64], qdd: &mut [f64]) {
        let n = self.home.len();
        let mut current = 0usize;
        for (k, &tk) in t.iter().enumerate() {
            while current + 1 < self.moves.len() && self.moves[current + 1].start <= tk {
                current += 1;
            }
            let r = k * n..(k + 1) * n;
            match self.moves.get(current).filter(|mv| mv.start <= tk) {
                None => {
                    q[r.clone()].copy_from_slice(&self.home);
                    qd[r.clone()].fill(0.0);
                    qdd[r].fill(0.0);
                }
                Some(mv) => {
                    let s = ((tk - mv.start) / mv.duration).min(1.0);
                    let moving = s < 1.0;
                    for j in 0..n {
                        let d = mv.delta[j];
                        q[k * n + j] = mv.from[j] + d * s * s * (3.0 - 2.0 * s);
                        if moving {
                            qd[k * n + j] = d * 6.0 * s * (1.0 - s) / mv.duration;
                            qdd[k * n + j] = d * (6.0 - 12.0 * s) / (mv.duration * mv.duration);
                        } else {
                            qd[k * n + j] = 0.0;
                            qdd[k * n + j] = 0.0;
                        }
                    }
                }
            }
        }
    }
}

/// Draws the taught points and the visits of a production-like log covering the record.
fn cycle_moves(
    limits: &ExcitationLimits,
    config: &SimulationConfig,
    cycle: &CycleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<CycleMoves, DatasetError> {
    let n = limits.joints();
    let kappa = config.safety;
    let mut lo = vec![0.0; n];
    let mut hi = vec![0.0; n];
    for j in 0..n {
        let (a, b) = (
            limits.q_min[j] + config.margin,
            limits.q_max[j] - config.margin,
        );
        if a >= b {
            return Err(invalid_limits(
                Some(j),
                format!(
                    "the position range [{}, {}] is not wider than twice the margin {}",
                    limits.q_min[j], limits.q_max[j], config.margin
                ),
            ));
        }
        let (c, w) = (0.5 * (a + b), 0.5 * (b - a) * kappa);
        lo[j] = c - w;
        hi[j] = c + w;
    }
    let points: Vec<Vec<f64>> = (0..cycle.points)
        .map(|_| (0..n).map(|j| rng.random_range(lo[j]..hi[j])).collect())
        .collect();
    let record = config.samples as f64 * config.period;
    let mut gaussian = Gaussian::default();
    let mut visit = |p: &[f64], rng: &mut ChaCha8Rng| -> Vec<f64> {
        (0..n)
            .map(|j| (p[j] + cycle.jitter * gaussian.sample(rng)).clamp(lo[j], hi[j]))
            .collect()
    };
    let home = visit(&points[0], rng);
    let mut at = home.clone();
    let mut t = 0.0;
    let mut moves = Vec::new();
    let mut next = 1usize;
    while t < record {
        let target = visit(&points[next % cycle.points], rng);
        next += 1;
        let delta: Vec<f64> = target.iter().zip(&at).map(|(b, a)| b - a).collect();
        let mut duration = if cycle.move_max > cycle.move_min {
            rng.random_range(cycle.move_min..cycle.move_max)
        } else {
            cycle.move_min
        };
        for (j, d) in delta.iter().enumerate() {
            if let Some(v) = limits.qd_max() {
                duration = duration.max(1.5 * d.abs() / (kappa * v[j]));
            }
            if let Some(a) = limits.qdd_max() {
                duration = duration.max((6.0 * d.abs() / (kappa * a[j])).sqrt());
            }
        }
        let dwell = if cycle.dwell_max > cycle.dwell_min {
            rng.random_range(cycle.dwell_min..cycle.dwell_max)
        } else {
            cycle.dwell_min
        };
        moves.push(Move {
            start: t,
            duration,
            from: at,
            delta,
        });
        at = target;
        t += duration + dwell;
    }
    Ok(CycleMoves { home, moves })
}

/// Simulates the identification experiment on a robot with known dynamics: an excitation
/// trajectory inside its position limits and velocity/acceleration ratings, torques from the
/// ground-truth Newton-Euler model (armature and friction included).
pub fn simulate_robot(
    robot: &crate::robot::Robot,
    config: &SimulationConfig,
) -> Result<Dataset, DatasetError> {
    let model =
        crate::dynamics::RigidBodyModel::new(robot).map_err(|_| DatasetError::NoKnownDynamics {
            robot: robot.name().to_owned(),
        })?;
    let (q_min, q_max) = robot.position_limits();
    let ratings = |f: fn(&crate::robot::JointLimits) -> Option<f64>| -> Option<Vec<f64>> {
        robot.joints().iter().map(|j| f(&j.limits)).collect()
    };
    let limits =
        ExcitationLimits::new(q_min, q_max, ratings(|l| l.qd_max), ratings(|l| l.qdd_max))?;
    simulate(&limits, config, |q, qd, qdd, tau| {
        model.torque(q, qd, qdd, tau)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> ExcitationLimits {
        ExcitationLimits::new(
            vec![-2.0, -1.0, 0.5],
            vec![2.0, 2.5, 1.5],
            Some(vec![1.0, 0.8, 2.0]),
            Some(vec![3.0, 2.0, 0.5]),
        )
        .unwrap()
    }

    fn config() -> SimulationConfig {
        SimulationConfig {
            samples: 400,
            period: 0.05,
            harmonics: 4,
            seed: 7,
            ..SimulationConfig::default()
        }
    }

    /// A smooth, state-dependent stand-in for the inverse dynamics.
    fn torque(q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        for j in 0..q.len() {
            tau[j] = 2.0 * qdd[j] + 0.3 * qd[j] + 9.81 * q[j].sin() + 0.1 * (j as f64);
        }
    }

    /// Max over a dense grid of |value| / limit for each constraint, asserting they hold.
    fn check_limits(
        traj: &ExcitationTrajectory,
        limits: &ExcitationLimits,
        config: &SimulationConfig,
    ) -> f64 {
        let n = traj.joints();
        let (mut q, mut qd, mut qdd) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let duration = config.samples as f64 * config.period;
        let points = 50_000;
        let mut worst: f64 = 0.0;
        for i in 0..=points {
            let t = duration * i as f64 / points as f64;
            traj.eval(t, &mut q, &mut qd, &mut qdd);
            for j in 0..n {
                let lo = limits.q_min()[j] + config.margin;
                let hi = limits.q_max()[j] - config.margin;
                let c = 0.5 * (lo + hi);
                let w = 0.5 * (hi - lo);
                assert!(
                    q[j] >= lo && q[j] <= hi,
                    "q{} = {} outside [{lo}, {hi}] at t = {t}",
                    j + 1,
                    q[j]
                );
                let mut ratio = (q[j] - c).abs() / w;
                if let Some(v) = limits.qd_max() {
                    assert!(qd[j].abs() <= v[j], "qd{} = {} at t = {t}", j + 1, qd[j]);
                    ratio = ratio.max(qd[j].abs() / v[j]);
                }
                if let Some(a) = limits.qdd_max() {
                    assert!(qdd[j].abs() <= a[j], "qdd{} = {} at t = {t}", j + 1, qdd[j]);
                    ratio = ratio.max(qdd[j].abs() / a[j]);
                }
                // With the safety factor, no constraint may exceed κ.
                assert!(
                    ratio <= config.safety * (1.0 + 1e-12),
                    "ratio {ratio} joint {j} t {t}"
                );
                worst = worst.max(ratio);
            }
        }
        worst
    }

    #[test]
    fn limits_are_respected_on_a_dense_grid_and_the_motion_is_rich() {
        let cfg = config();
        let lim = limits();
        let traj = ExcitationTrajectory::generate(&lim, &cfg).unwrap();
        let worst = check_limits(&traj, &lim, &cfg);
        // The binding constraint is reached up to the small grid slack.
        assert!(worst > 0.97 * cfg.safety, "worst {worst}");
        // Position limits only, a margin, a different seed and more harmonics.
        let lim = ExcitationLimits::new(vec![-3.0, 0.0], vec![1.0, 0.3], None, None).unwrap();
        let cfg = SimulationConfig {
            harmonics: 6,
            margin: 0.05,
            seed: 99,
            ..config()
        };
        let traj = ExcitationTrajectory::generate(&lim, &cfg).unwrap();
        assert!(check_limits(&traj, &lim, &cfg) > 0.97 * cfg.safety);
    }

    #[test]
    fn base_frequency_and_periodicity() {
        let cfg = SimulationConfig::default();
        assert_eq!(cfg.cycles(), 50);
        assert_eq!(cfg.joint_cycles(6), vec![50, 47, 43, 41, 37, 31]);
        assert!((cfg.base_angular_frequency() - TAU / 10.0).abs() < 1e-15);
        let cfg = config();
        assert_eq!(cfg.cycles(), 400 / 32);
        assert_eq!(cfg.joint_cycles(3), vec![12, 11, 7]);
        let traj = ExcitationTrajectory::generate(&limits(), &cfg).unwrap();
        assert!((traj.base_period() - 400.0 * 0.05 / 12.0).abs() < 1e-12);
        let record = 400.0 * 0.05;
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        let (mut x, mut y) = ([0.0; 3], [0.0; 3]);
        traj.eval(0.37, &mut a, &mut x, &mut y);
        // Each joint repeats with its own period; the whole vector only after the record.
        for j in 0..3 {
            let period = TAU / traj.joint_angular_frequencies()[j];
            traj.eval(0.37 + period, &mut b, &mut x, &mut y);
            assert!((a[j] - b[j]).abs() < 1e-9);
        }
        traj.eval(0.37 + traj.base_period(), &mut b, &mut x, &mut y);
        assert!(
            (1..3).any(|j| (a[j] - b[j]).abs() > 1e-3),
            "the state must not repeat"
        );
        traj.eval(0.37 + record, &mut b, &mut x, &mut y);
        for j in 0..3 {
            assert!((a[j] - b[j]).abs() < 1e-9);
        }
    }

    #[test]
    fn default_record_has_no_repeated_states() {
        // A repeated state would leak training samples into a random test split.
        let lim = ExcitationLimits::new(
            vec![-1.0; 6],
            vec![1.0; 6],
            Some(vec![2.0; 6]),
            Some(vec![5.0; 6]),
        )
        .unwrap();
        let cfg = SimulationConfig::default();
        let traj = ExcitationTrajectory::generate(&lim, &cfg).unwrap();
        let mut states: Vec<[f64; 6]> = (0..cfg.samples)
            .map(|i| {
                let (mut q, mut qd, mut qdd) = ([0.0; 6], [0.0; 6], [0.0; 6]);
                traj.eval(i as f64 * cfg.period, &mut q, &mut qd, &mut qdd);
                q
            })
            .collect();
        states.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let closest = states
            .windows(2)
            .map(|w| {
                w[0].iter()
                    .zip(&w[1])
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max)
            })
            .fold(f64::INFINITY, f64::min);
        assert!(
            closest > 1e-6,
            "two samples share a configuration (distance {closest})"
        );
    }

    #[test]
    fn derivatives_are_exact() {
        let traj = ExcitationTrajectory::generate(&limits(), &config()).unwrap();
        let n = traj.joints();
        let h = 1e-5;
        let eval = |t: f64| {
            let (mut q, mut qd, mut qdd) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
            traj.eval(t, &mut q, &mut qd, &mut qdd);
            (q, qd, qdd)
        };
        for i in 0..200 {
            let t = i as f64 * 0.1013;
            let (_, qd, qdd) = eval(t);
            let (qp, qdp, _) = eval(t + h);
            let (qm, qdm, _) = eval(t - h);
            for j in 0..n {
                let fd_v = (qp[j] - qm[j]) / (2.0 * h);
                let fd_a = (qdp[j] - qdm[j]) / (2.0 * h);
                assert!(
                    (fd_v - qd[j]).abs() < 1e-6,
                    "qd t={t} j={j}: {fd_v} vs {}",
                    qd[j]
                );
                assert!(
                    (fd_a - qdd[j]).abs() < 1e-6,
                    "qdd t={t} j={j}: {fd_a} vs {}",
                    qdd[j]
                );
            }
        }
    }

    #[test]
    fn zero_noise_gives_the_closure_torque_exactly() {
        let cfg = config();
        let d = simulate(&limits(), &cfg, torque).unwrap();
        assert_eq!(d.len(), 400);
        assert_eq!(d.joints(), 3);
        assert_eq!(d.qd_source(), DerivativeSource::Analytic);
        assert_eq!(d.qdd_source(), DerivativeSource::Analytic);
        assert!(d.summary().derivatives.starts_with("qd, qdd analytic"));
        let traj = ExcitationTrajectory::generate(&limits(), &cfg).unwrap();
        let mut expected = [0.0; 3];
        let (mut q, mut qd, mut qdd) = ([0.0; 3], [0.0; 3], [0.0; 3]);
        for (k, s) in d.samples().enumerate() {
            assert_eq!(s.t, k as f64 * 0.05);
            traj.eval(s.t, &mut q, &mut qd, &mut qdd);
            assert_eq!((s.q, s.qd, s.qdd), (&q[..], &qd[..], &qdd[..]));
            torque(s.q, s.qd, s.qdd, &mut expected);
            assert_eq!(s.tau, &expected[..]);
        }
    }

    #[test]
    fn same_seed_same_dataset_different_seed_different() {
        let cfg = SimulationConfig {
            noise_tau: 0.1,
            noise_q: 1e-3,
            ..config()
        };
        let a = simulate(&limits(), &cfg, torque).unwrap();
        let b = simulate(&limits(), &cfg, torque).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.fingerprint(), b.fingerprint());
        let c = simulate(
            &limits(),
            &SimulationConfig {
                seed: 8,
                ..cfg.clone()
            },
            torque,
        )
        .unwrap();
        assert_ne!(a.fingerprint(), c.fingerprint());
        assert_ne!(a.q_flat(), c.q_flat());
        assert_ne!(a.tau_flat(), c.tau_flat());
    }

    fn mean_std(v: &[f64]) -> (f64, f64) {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
        (mean, var.sqrt())
    }

    #[test]
    fn noise_has_the_requested_sigma() {
        let base = SimulationConfig {
            samples: 3000,
            period: 0.05,
            harmonics: 4,
            seed: 3,
            ..Default::default()
        };
        let clean = simulate(&limits(), &base, torque).unwrap();
        let (s_tau, s_q) = (0.5, 0.01);
        let noisy = simulate(
            &limits(),
            &SimulationConfig {
                noise_tau: s_tau,
                noise_q: s_q,
                ..base
            },
            torque,
        )
        .unwrap();
        let dtau: Vec<f64> = noisy
            .tau_flat()
            .iter()
            .zip(clean.tau_flat())
            .map(|(a, b)| a - b)
            .collect();
        let dq: Vec<f64> = noisy
            .q_flat()
            .iter()
            .zip(clean.q_flat())
            .map(|(a, b)| a - b)
            .collect();
        // 9000 draws each: the std estimate is within ~0.75 % (1σ); allow 5 %.
        for (d, sigma) in [(&dtau, s_tau), (&dq, s_q)] {
            let (mean, std) = mean_std(d);
            assert!((std / sigma - 1.0).abs() < 0.05, "std {std} vs {sigma}");
            assert!(
                mean.abs() < 4.0 * sigma / (d.len() as f64).sqrt(),
                "mean {mean}"
            );
            // Gaussian: about 68.3 % within one σ.
            let inside = d.iter().filter(|x| x.abs() < sigma).count() as f64 / d.len() as f64;
            assert!((inside - 0.6827).abs() < 0.02, "inside {inside}");
        }
        // Derivatives stay analytic and noise-free.
        assert_eq!(noisy.qd_flat(), clean.qd_flat());
        assert_eq!(noisy.qdd_flat(), clean.qdd_flat());
        // The torque and position noises are independent.
        let corr = dtau.iter().zip(&dq).map(|(a, b)| a * b).sum::<f64>()
            / (dtau.len() as f64 * s_tau * s_q);
        assert!(corr.abs() < 0.05, "correlation {corr}");
    }

    #[test]
    fn estimated_derivatives_option() {
        let cfg = SimulationConfig {
            estimate_derivatives: true,
            ..config()
        };
        let est = simulate(&limits(), &cfg, torque).unwrap();
        let exact = simulate(&limits(), &config(), torque).unwrap();
        assert!(est.qd_source().is_estimated());
        assert!(est.summary().derivatives.contains("estimated"));
        assert_eq!(est.tau_flat(), exact.tau_flat());
        // 12 base periods with 4 harmonics over 400 samples: ≥ 8 samples per fastest period.
        let rel = |a: &[f64], b: &[f64]| {
            let err = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            let norm = b.iter().map(|y| y * y).sum::<f64>();
            (err / norm).sqrt()
        };
        assert!(rel(est.qd_flat(), exact.qd_flat()) < 0.05);
        assert!(rel(est.qdd_flat(), exact.qdd_flat()) < 0.2);
    }

    #[test]
    fn bad_torque_closure_is_reported() {
        let e = simulate(&limits(), &config(), |_, _, _, tau: &mut [f64]| {
            tau[0] = 1.0;
            tau[2] = 1.0;
        })
        .unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::NonFinite {
                    at: Location::Sample {
                        sample: 0,
                        quantity: "tau",
                        joint: Some(1)
                    },
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains("sample 0 (0-based), tau[1]"), "{e}");
    }

    #[test]
    fn invalid_configs() {
        let bad = [
            SimulationConfig {
                samples: 9,
                ..config()
            },
            SimulationConfig {
                period: 0.0,
                ..config()
            },
            SimulationConfig {
                period: f64::NAN,
                ..config()
            },
            SimulationConfig {
                harmonics: 0,
                ..config()
            },
            SimulationConfig {
                cycles: Some(0),
                ..config()
            },
            SimulationConfig {
                cycles: Some(50),
                ..config()
            },
            SimulationConfig {
                samples: 10,
                harmonics: 5,
                ..config()
            },
            SimulationConfig {
                noise_tau: -1.0,
                ..config()
            },
            SimulationConfig {
                noise_q: f64::INFINITY,
                ..config()
            },
            SimulationConfig {
                safety: 1.5,
                ..config()
            },
            SimulationConfig {
                margin: -0.1,
                ..config()
            },
            // Found by the API contract check: the default cycle count multiplied these out of
            // range (a panic in a debug build, a wrapped product in a release build).
            SimulationConfig {
                harmonics: usize::MAX - 1,
                ..config()
            },
            SimulationConfig {
                harmonics: usize::MAX,
                cycles: Some(usize::MAX),
                ..config()
            },
            SimulationConfig {
                derivative_window: usize::MAX - 1,
                ..config()
            },
            SimulationConfig {
                cycle: Some(CycleConfig {
                    points: usize::MAX,
                    ..CycleConfig::default()
                }),
                ..config()
            },
        ];
        for cfg in bad {
            let e = simulate(&limits(), &cfg, torque).unwrap_err();
            assert!(
                matches!(e, DatasetError::InvalidConfig { .. }),
                "{cfg:?}: {e:?}"
            );
        }
        assert!(SimulationConfig::default().validate().is_ok());
        // Explicit cycles just below Nyquist are fine: 2 · 4 · 49 = 392 < 400.
        assert!(
            SimulationConfig {
                cycles: Some(49),
                ..config()
            }
            .validate()
            .is_ok()
        );
        // A margin eating the whole range.
        let e = simulate(
            &limits(),
            &SimulationConfig {
                margin: 0.5,
                ..config()
            },
            torque,
        )
        .unwrap_err();
        assert!(
            matches!(e, DatasetError::InvalidLimits { joint: Some(2), .. }),
            "{e:?}"
        );
        assert!(e.to_string().contains("joint q3"), "{e}");
    }

    #[test]
    fn invalid_limits() {
        let e = ExcitationLimits::new(vec![], vec![], None, None).unwrap_err();
        assert!(matches!(e, DatasetError::InvalidLimits { joint: None, .. }));
        let e = ExcitationLimits::new(vec![0.0, 0.0], vec![1.0], None, None).unwrap_err();
        assert!(
            e.to_string().contains("q_max has 1 values but q_min has 2"),
            "{e}"
        );
        let e = ExcitationLimits::new(vec![0.0, 1.0], vec![1.0, 1.0], None, None).unwrap_err();
        assert!(matches!(
            e,
            DatasetError::InvalidLimits { joint: Some(1), .. }
        ));
        let e = ExcitationLimits::new(vec![0.0], vec![1.0], Some(vec![0.0]), None).unwrap_err();
        assert!(e.to_string().contains("qd_max = 0"), "{e}");
        let e =
            ExcitationLimits::new(vec![0.0], vec![1.0], None, Some(vec![f64::NAN])).unwrap_err();
        assert!(e.to_string().contains("qdd_max"), "{e}");
        let e =
            ExcitationLimits::new(vec![0.0], vec![1.0], Some(vec![1.0, 2.0]), None).unwrap_err();
        assert!(matches!(e, DatasetError::InvalidLimits { joint: None, .. }));
        let e = ExcitationTrajectory::from_coefficients(
            1.0,
            vec![0.0, 0.0],
            vec![1.0; 4],
            vec![1.0; 3],
        )
        .unwrap_err();
        assert!(matches!(e, DatasetError::InvalidLimits { .. }));
        let mut b = vec![1.0; 4];
        b[3] = f64::NAN;
        let e = ExcitationTrajectory::from_coefficients(1.0, vec![0.0, 0.0], vec![1.0; 4], b)
            .unwrap_err();
        assert!(
            matches!(e, DatasetError::InvalidLimits { joint: Some(1), .. }),
            "{e:?}"
        );
    }

    #[test]
    fn default_record_at_full_size_is_fast_and_valid() {
        let lim = ExcitationLimits::new(
            vec![-3.0; 6],
            vec![3.0; 6],
            Some(vec![2.0; 6]),
            Some(vec![5.0; 6]),
        )
        .unwrap();
        let d = simulate(
            &lim,
            &SimulationConfig {
                noise_tau: 0.2,
                ..Default::default()
            },
            torque,
        )
        .unwrap();
        assert_eq!((d.len(), d.joints()), (2000, 6));
        assert_eq!(d.t()[1999], 1999.0 * 0.25);
        let s = d.summary();
        for j in 0..6 {
            assert!(s.q[j].min >= -2.7 - 1e-9 && s.q[j].max <= 2.7 + 1e-9);
            assert!(s.qd[j].max <= 1.8 + 1e-9 && s.qdd[j].max <= 4.5 + 1e-9);
        }
        // Round trip through CSV of a simulated dataset.
        let back = crate::dataset::parse_csv(&crate::dataset::to_csv(&d), Some(6)).unwrap();
        assert_eq!(back.fingerprint(), d.fingerprint());
    }

    fn six_joint_limits() -> ExcitationLimits {
        ExcitationLimits::new(
            vec![-3.0; 6],
            vec![3.0; 6],
            Some(vec![2.0; 6]),
            Some(vec![5.0; 6]),
        )
        .unwrap()
    }

    #[test]
    fn old_settings_give_the_same_datasets_as_before() {
        // Fingerprints of the reference robot's datasets as `jouleplan simulate` wrote them
        // before the base period, the Stribeck term, the filtered derivatives and the cycle
        // existed (`--samples 300 --seed 3 --noise-tau 0.1 --noise-q 0.001` and `--samples 50
        // --seed 1`): old settings must not change a bit.
        let robot = crate::robot::Robot::from_json(include_str!(
            "../../fixtures/robots/food-robot-6dof.json"
        ))
        .unwrap();
        let a = simulate_robot(
            &robot,
            &SimulationConfig {
                samples: 300,
                noise_tau: 0.1,
                noise_q: 0.001,
                seed: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let c = simulate_robot(
            &robot,
            &SimulationConfig {
                samples: 50,
                seed: 1,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(a.fingerprint(), "ba4b17dc884b7102");
        assert_eq!(c.fingerprint(), "989297f8f9f1bb69");
    }

    #[test]
    fn a_base_period_moves_every_joint_in_a_short_record() {
        let lim = six_joint_limits();
        // 10 s at 250 Hz: with the record-length cycles the slowest harmonics barely move.
        let short = SimulationConfig {
            samples: 2500,
            period: 0.004,
            seed: 5,
            ..Default::default()
        };
        let old = simulate(&lim, &short, torque).unwrap().summary();
        let new = simulate(
            &lim,
            &SimulationConfig {
                base_period: Some(10.0),
                ..short.clone()
            },
            torque,
        )
        .unwrap()
        .summary();
        for j in 0..6 {
            let span = new.q[j].max - new.q[j].min;
            assert!(span > 1.5, "joint {j} spans {span} rad of 5.4");
            assert!(new.q[j].min >= -2.7 - 1e-9 && new.q[j].max <= 2.7 + 1e-9);
            assert!(new.qd[j].max <= 1.8 + 1e-9 && new.qdd[j].max <= 4.5 + 1e-9);
        }
        let old_min_span = (0..6)
            .map(|j| old.q[j].max - old.q[j].min)
            .fold(f64::INFINITY, f64::min);
        assert!(old_min_span < 1.5, "{old_min_span}");
        // Validation: Nyquist and the conflict with cycles, naming the field.
        let bad = SimulationConfig {
            base_period: Some(0.03),
            ..short.clone()
        };
        assert!(matches!(
            bad.validate(),
            Err(DatasetError::InvalidConfig {
                field: "base_period",
                ..
            })
        ));
        let both = SimulationConfig {
            base_period: Some(10.0),
            cycles: Some(3),
            ..short.clone()
        };
        assert!(matches!(
            both.validate(),
            Err(DatasetError::InvalidConfig {
                field: "cycles",
                ..
            })
        ));
        for v in [f64::NAN, f64::INFINITY, -1.0] {
            let c = SimulationConfig {
                base_period: Some(v),
                ..short.clone()
            };
            assert!(c.validate().is_err());
        }
    }

    #[test]
    fn filtered_derivatives_beat_raw_differences_on_noisy_positions() {
        let lim = six_joint_limits();
        let base = SimulationConfig {
            samples: 2500,
            period: 0.004,
            base_period: Some(10.0),
            seed: 2,
            ..Default::default()
        };
        let exact = simulate(&lim, &base, torque).unwrap();
        let noisy = |window| {
            simulate(
                &lim,
                &SimulationConfig {
                    noise_q: 1e-4,
                    estimate_derivatives: true,
                    derivative_window: window,
                    ..base.clone()
                },
                torque,
            )
            .unwrap()
        };
        let rms = |a: &[f64], b: &[f64]| {
            (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
        };
        let raw = noisy(0);
        let sg = noisy(10);
        let (raw_qdd, sg_qdd) = (
            rms(raw.qdd_flat(), exact.qdd_flat()),
            rms(sg.qdd_flat(), exact.qdd_flat()),
        );
        assert!(
            sg_qdd < 0.05 * raw_qdd,
            "qdd error {sg_qdd} vs raw {raw_qdd}"
        );
        assert!(rms(sg.qd_flat(), exact.qd_flat()) < rms(raw.qd_flat(), exact.qd_flat()));
        // Noise-free positions: the filter's bias is small against the signal.
        let clean = simulate(
            &lim,
            &SimulationConfig {
                estimate_derivatives: true,
                derivative_window: 10,
                ..base.clone()
            },
            torque,
        )
        .unwrap();
        let signal = rms(exact.qdd_flat(), &vec![0.0; exact.qdd_flat().len()]);
        assert!(rms(clean.qdd_flat(), exact.qdd_flat()) < 0.01 * signal);
        let too_wide = SimulationConfig {
            estimate_derivatives: true,
            derivative_window: 5000,
            ..base
        };
        assert!(matches!(
            too_wide.validate(),
            Err(DatasetError::InvalidConfig {
                field: "derivative_window",
                ..
            })
        ));
    }

    #[test]
    fn stribeck_friction_adds_a_low_speed_excess() {
        let lim = six_joint_limits();
        let base = SimulationConfig {
            samples: 400,
            period: 0.05,
            base_period: Some(8.0),
            seed: 4,
            ..Default::default()
        };
        let a = simulate(&lim, &base, torque).unwrap();
        let b = simulate(
            &lim,
            &SimulationConfig {
                stribeck: 2.0,
                stribeck_velocity: 0.1,
                ..base.clone()
            },
            torque,
        )
        .unwrap();
        for i in 0..a.len() {
            for j in 0..6 {
                let v = a.qd(i)[j];
                let d = b.tau(i)[j] - a.tau(i)[j];
                let expected = 2.0 * (-(v / 0.1f64).powi(2)).exp() * v.signum();
                assert!((d - expected).abs() < 1e-12, "{d} vs {expected}");
            }
        }
        let bad = SimulationConfig {
            stribeck_velocity: 0.0,
            ..base
        };
        assert!(matches!(
            bad.validate(),
            Err(DatasetError::InvalidConfig {
                field: "stribeck_velocity",
                ..
            })
        ));
    }

    #[test]
    fn a_production_log_repeats_its_taught_points_within_the_ratings() {
        let lim = six_joint_limits();
        let config = SimulationConfig {
            samples: 2000,
            period: 0.25,
            seed: 9,
            cycle: Some(CycleConfig::default()),
            ..Default::default()
        };
        let d = simulate(&lim, &config, torque).unwrap();
        let again = simulate(&lim, &config, torque).unwrap();
        assert_eq!(d.fingerprint(), again.fingerprint());
        // At rest (dwells) the robot is within a few jitters of one of 4 taught points.
        let mut rest: Vec<Vec<f64>> = Vec::new();
        for i in 0..d.len() {
            assert!(d.qd(i).iter().all(|v| v.abs() <= 1.8 + 1e-9));
            assert!(d.qdd(i).iter().all(|v| v.abs() <= 4.5 + 1e-9));
            assert!(d.q(i).iter().all(|v| v.abs() <= 2.7 + 1e-9));
            if d.qd(i).iter().all(|v| *v == 0.0) {
                rest.push(d.q(i).to_vec());
            }
        }
        assert!(rest.len() > 100, "{} samples at rest", rest.len());
        let mut clusters: Vec<Vec<f64>> = Vec::new();
        for p in &rest {
            let near = clusters
                .iter()
                .any(|c| c.iter().zip(p).all(|(a, b)| (a - b).abs() < 0.3));
            if !near {
                clusters.push(p.clone());
            }
        }
        assert_eq!(clusters.len(), 4, "{clusters:?}");
        // Visits differ by the jitter: not every dwell at a point is the same.
        let distinct = rest.windows(2).filter(|w| w[0] != w[1]).count();
        assert!(distinct > 10);
        let bad = SimulationConfig {
            cycle: Some(CycleConfig {
                points: 1,
                ..CycleConfig::default()
            }),
            ..config
        };
        assert!(matches!(
            bad.validate(),
            Err(DatasetError::InvalidConfig {
                field: "cycle_points",
                ..
            })
        ));
    }
}
