//! A dataset quality report: can this data support an identification method?
//!
//! * **Duration and sampling**: samples, record length, mean period.
//! * **Coverage per joint**: the range of `q` as a fraction of the joint's range, the peak
//!   |qd| and |qdd| as fractions of the ratings (or absolute when the robot has none).
//! * **Excitation richness**: the column-scaled linear-in-parameters regressor `Y(q, qd, qdd)`
//!   of the data ([`super::physical`]) against the same regressor on random states inside the
//!   limits. The random states give the number `r0` of parameter combinations the robot's
//!   structure makes identifiable; the data's rank says how many of them it excites, and the
//!   condition number `s_1 / s_r0` how well (large: some combinations are determined by noise).
//! * **Warnings**: data too short, joints that barely move, a poorly excited regressor, and a
//!   black-box method on data covering little of the workspace.
//!
//! All of it is computed from the data and the robot description alone (no training).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::model::Method;
use super::physical::{RANK_TOLERANCE, regressor_singular_values};
use super::{IdentifyError, SampleSet, Samples};
use crate::robot::Robot;

/// Shortest record (s) without a warning.
pub const MIN_DURATION_S: f64 = 10.0;
/// A joint whose positions span less than this fraction of its range "barely moves".
pub const MIN_SPAN: f64 = 0.05;
/// Condition numbers of the scaled regressor above this are warned about.
pub const MAX_CONDITION: f64 = 1e4;
/// Workspace coverage ([`QualityReport::workspace_coverage`]) below which black-box methods
/// are warned about.
pub const BLACK_BOX_MIN_COVERAGE: f64 = 0.5;
/// A random position is "near the data" when its RMS-per-joint distance to a recorded one,
/// in units of the joints' half-ranges, is at most this.
pub const NEAR: f64 = 0.25;
/// Most samples the regressor is formed from (evenly strided).
const REGRESSOR_SAMPLES: usize = 400;

/// One joint's coverage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointQuality {
    /// `[min, max]` of the positions, rad.
    pub q_range: [f64; 2],
    /// `(max - min) / (q_max - q_min)`.
    pub q_span: f64,
    /// Largest |qd|, rad/s.
    pub qd_peak: f64,
    /// `qd_peak / qd_max` when the joint has a velocity rating.
    pub qd_peak_fraction: Option<f64>,
    /// Largest |qdd|, rad/s^2.
    pub qdd_peak: f64,
    /// `qdd_peak / qdd_max` when the joint has an acceleration rating.
    pub qdd_peak_fraction: Option<f64>,
}

/// The report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityReport {
    pub samples: usize,
    /// Record length, s.
    pub duration_s: f64,
    /// Mean sampling period, s.
    pub mean_period_s: f64,
    pub joints: Vec<JointQuality>,
    /// Parameter combinations the robot's structure makes identifiable (`r0`).
    pub identifiable_parameters: usize,
    /// How many of them the data excites (numerical rank of its scaled regressor, at most `r0`).
    pub excited_parameters: usize,
    /// `s_1 / s_r0` of the data's scaled regressor (infinite when it excites fewer than `r0`).
    pub regressor_condition: f64,
    /// Fraction of random positions inside the limits that lie near a recorded one (RMS per
    /// joint within [`NEAR`] of the half-ranges): how much of the workspace a black-box model
    /// has evidence for.
    pub workspace_coverage: f64,
    /// Human-readable warnings (empty: nothing to say).
    pub warnings: Vec<String>,
}

impl QualityReport {
    /// One line per figure, for a terminal.
    pub fn to_text(&self) -> String {
        let mut out = format!(
            "dataset: {} samples, {:.3} s (mean period {:.4} s); regressor: {} of {} parameter \
             combinations excited, condition {:.3e}; workspace near the data: {:.0} %\n",
            self.samples,
            self.duration_s,
            self.mean_period_s,
            self.excited_parameters,
            self.identifiable_parameters,
            self.regressor_condition,
            100.0 * self.workspace_coverage
        );
        for (i, j) in self.joints.iter().enumerate() {
            let frac =
                |f: Option<f64>| f.map_or(String::new(), |f| format!(" ({:.0} %)", 100.0 * f));
            out.push_str(&format!(
                "  joint {}: q [{:.4}, {:.4}] rad ({:.1} % of range), |qd| <= {:.4} rad/s{}, \
                 |qdd| <= {:.4} rad/s^2{}\n",
                i + 1,
                j.q_range[0],
                j.q_range[1],
                100.0 * j.q_span,
                j.qd_peak,
                frac(j.qd_peak_fraction),
                j.qdd_peak,
                frac(j.qdd_peak_fraction)
            ));
        }
        for w in &self.warnings {
            out.push_str(&format!("warning: {w}\n"));
        }
        out
    }
}

/// Random states inside the limits (ratings or 1 where none), for the structural rank.
fn random_states(robot: &Robot, count: usize) -> SampleSet {
    let n = robot.dof();
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
    let mut set = SampleSet {
        dof: n,
        ..SampleSet::default()
    };
    for _ in 0..count {
        for j in robot.joints() {
            set.q.push(rng.random_range(j.limits.q_min..j.limits.q_max));
            set.qd
                .push(rng.random_range(-1.0..1.0) * j.limits.qd_max.unwrap_or(1.0));
            set.qdd
                .push(rng.random_range(-1.0..1.0) * j.limits.qdd_max.unwrap_or(1.0));
            set.tau.push(0.0);
        }
    }
    set
}

fn rank(sv: &[f64]) -> usize {
    let top = sv.first().copied().unwrap_or(0.0);
    sv.iter().filter(|&&s| s > top * RANK_TOLERANCE).count()
}

/// The quality report of `samples` (recorded over `duration_s` seconds) from `robot`, with the
/// warnings for `method` (`None`: no method-specific warning).
pub fn assess(
    robot: &Robot,
    samples: &Samples<'_>,
    duration_s: f64,
    method: Option<Method>,
) -> Result<QualityReport, IdentifyError> {
    let n = robot.dof();
    samples.check_dof(n)?;
    let len = samples.len();
    if len == 0 {
        return Err(IdentifyError::TooFewSamples { got: 0, need: 1 });
    }
    let mut joints = Vec::with_capacity(n);
    for (i, joint) in robot.joints().iter().enumerate() {
        let (mut lo, mut hi, mut vmax, mut amax) =
            (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
        for s in 0..len {
            let (q, qd, qdd, _) = samples.row(s);
            lo = lo.min(q[i]);
            hi = hi.max(q[i]);
            vmax = vmax.max(qd[i].abs());
            amax = amax.max(qdd[i].abs());
        }
        let l = &joint.limits;
        joints.push(JointQuality {
            q_range: [lo, hi],
            q_span: ((hi - lo) / (l.q_max - l.q_min)).clamp(0.0, 1.0),
            qd_peak: vmax,
            qd_peak_fraction: l.qd_max.map(|m| vmax / m),
            qdd_peak: amax,
            qdd_peak_fraction: l.qdd_max.map(|m| amax / m),
        });
    }
    let reference = random_states(robot, REGRESSOR_SAMPLES);
    let r0 = rank(&regressor_singular_values(robot, &reference.view(), 1)?);
    let stride = len.div_ceil(REGRESSOR_SAMPLES).max(1);
    let sv = regressor_singular_values(robot, samples, stride)?;
    let excited = rank(&sv).min(r0);
    let condition = if excited < r0 || r0 == 0 {
        f64::INFINITY
    } else {
        sv[0] / sv[r0 - 1]
    };
    let mut warnings = Vec::new();
    if duration_s < MIN_DURATION_S {
        warnings.push(format!(
            "the record lasts {duration_s:.2} s (under {MIN_DURATION_S} s): held-out errors \
             measure little"
        ));
    }
    let still: Vec<String> = joints
        .iter()
        .enumerate()
        .filter(|(_, j)| j.q_span < MIN_SPAN)
        .map(|(i, j)| format!("{} ({:.1} %)", i + 1, 100.0 * j.q_span))
        .collect();
    if !still.is_empty() {
        warnings.push(format!(
            "joints {} span less than {:.0} % of their range: a model is extrapolating \
             wherever they go elsewhere",
            still.join(", "),
            100.0 * MIN_SPAN
        ));
    }
    if excited < r0 {
        warnings.push(format!(
            "the data excites {excited} of the {r0} identifiable parameter combinations: the \
             physical and grey-box parameters are partly undetermined"
        ));
    } else if condition > MAX_CONDITION {
        warnings.push(format!(
            "the regressor's condition number is {condition:.2e} (over {MAX_CONDITION:.0e}): \
             the data excites some parameter combinations weakly"
        ));
    }
    let workspace_coverage = workspace_coverage(robot, samples, &reference);
    let black_box = matches!(method, Some(Method::IwoaRbf | Method::WoaRbf | Method::Bp));
    if black_box && workspace_coverage < BLACK_BOX_MIN_COVERAGE {
        warnings.push(format!(
            "only {:.0} % of the workspace lies near the data: a black-box model ({}) has no \
             evidence elsewhere and its predictions there are guesses; grey-box or physical \
             extrapolate with the robot's structure",
            100.0 * workspace_coverage,
            method.map(Method::name).unwrap_or_default()
        ));
    }
    if matches!(method, Some(Method::Physical | Method::GreyBox)) && excited < r0 {
        warnings.push(format!(
            "{} needs the data to excite the parameter combinations it identifies",
            method.map(Method::name).unwrap_or_default()
        ));
    }
    let mean_period_s = if len > 1 {
        duration_s / (len - 1) as f64
    } else {
        0.0
    };
    Ok(QualityReport {
        samples: len,
        duration_s,
        mean_period_s,
        joints,
        identifiable_parameters: r0,
        excited_parameters: excited,
        regressor_condition: condition,
        workspace_coverage,
        warnings,
    })
}

/// The fraction of `reference`'s positions near a position of `samples` (see
/// [`QualityReport::workspace_coverage`]).
fn workspace_coverage(robot: &Robot, samples: &Samples<'_>, reference: &SampleSet) -> f64 {
    let n = robot.dof();
    let half: Vec<f64> = robot
        .joints()
        .iter()
        .map(|j| 0.5 * (j.limits.q_max - j.limits.q_min))
        .collect();
    let stride = samples.len().div_ceil(2000).max(1);
    let recorded: Vec<&[f64]> = (0..samples.len())
        .step_by(stride)
        .map(|s| samples.row(s).0)
        .collect();
    let limit = NEAR * NEAR * n as f64;
    let view = reference.view();
    let near = (0..view.len())
        .filter(|&s| {
            let q = view.row(s).0;
            recorded.iter().any(|r| {
                (0..n)
                    .map(|j| ((q[j] - r[j]) / half[j]).powi(2))
                    .sum::<f64>()
                    <= limit
            })
        })
        .count();
    near as f64 / view.len().max(1) as f64
}

/// [`assess`] on a dataset.
pub fn assess_dataset(
    robot: &Robot,
    dataset: &crate::dataset::Dataset,
    method: Option<Method>,
) -> Result<QualityReport, IdentifyError> {
    let samples = Samples::new(
        robot.dof(),
        dataset.q_flat(),
        dataset.qd_flat(),
        dataset.qdd_flat(),
        dataset.tau_flat(),
    )?;
    assess(robot, &samples, dataset.duration(), method)
}
