//! Logged robot samples: the validated [`Dataset`], its CSV and JSON formats, numerical
//! differentiation of missing derivatives, and the excitation simulator ([`simulate()`]).
//!
//! # The dataset
//!
//! A [`Dataset`] is a time series of samples `t, q, qd, qdd, tau` for an N-joint robot. It is a
//! validated domain type: once it exists, it has N ≥ 1 joints, at least [`MIN_SAMPLES`]
//! samples, only finite values, strictly increasing time and one value per joint for every
//! quantity. Each quantity is stored as one row-major `Vec<f64>` (samples × joints), so
//! [`Dataset::q`] returns one sample's joint vector as a slice. Positions and torques are always
//! taken as given; for the velocities and accelerations the dataset records a
//! [`DerivativeSource`]: measured, analytic (simulated) or estimated by finite differences.
//!
//! # CSV format
//!
//! A header line and one line per sample:
//!
//! ```text
//! t,q1,q2,qd1,qd2,qdd1,qdd2,tau1,tau2
//! 0,0.1,-0.2,0,0,0,0,1.5,-3.25
//! ...
//! ```
//!
//! * Columns are found by name, in any order. Names are trimmed and compared
//!   case-insensitively: `t`, `qK`, `qdK`, `qddK`, `tauK` with `K` = 1..N written without
//!   leading zeros. Any other name is an error ([`DatasetError::UnknownColumns`] lists all of
//!   them), and so is a name given twice ([`DatasetError::DuplicateColumn`]).
//! * `t`, `q1..qN` and `tau1..tauN` are required; each quantity's joints must be numbered
//!   `1..N` without gaps, and all quantities must have the same N. `qd1..qdN` and
//!   `qdd1..qdN` are optional (all joints or none).
//! * Fields are separated by commas; a field may be double-quoted (CSV quoting as read by the
//!   `csv` crate), but a record may not span lines. Fields are trimmed. Every data field must
//!   be a finite number as parsed by Rust's `f64` parser: empty fields, unparsable text and
//!   non-finite values (`NaN`, `inf`, `-inf`, `infinity` in any case, or numbers beyond the
//!   `f64` range such as `1e999`) are errors.
//! * Every data line must have exactly as many fields as the header.
//! * Lines end with LF or CR LF. Line numbers in errors are physical 1-based line numbers
//!   (the header is line 1). **Blank lines** (empty or whitespace only) are accepted only after
//!   the last data line (trailing blank lines); a blank line anywhere else is an error, so
//!   nothing is silently dropped. A leading UTF-8 byte-order mark is ignored.
//! * `t` must be strictly increasing.
//!
//! Line numbers are counted by this module, not taken from `csv::Position`, whose line
//! counter is off after blank lines and with CR LF endings (rust-csv issues #208 and #395).
//!
//! # JSON format
//!
//! ```json
//! {"samples": [
//!   {"t": 0, "q": [0.1, -0.2], "qd": [0, 0], "qdd": [0, 0], "tau": [1.5, -3.25]},
//!   {"t": 0.25, "q": [0.11, -0.19], "qd": [0.04, 0.04], "qdd": [0.1, 0.1], "tau": [1.6, -3.2]}
//! ]}
//! ```
//!
//! One object with one field, `samples`: an array of sample objects with the fields `t`
//! (number), `q` and `tau` (arrays of N numbers) and the optional `qd` and `qdd` (arrays of N
//! numbers, or `null`/absent). Unknown fields are rejected at every level
//! (`deny_unknown_fields`). `qd` and `qdd` must each be given for all samples or for none. JSON
//! cannot express NaN or infinities, and a number beyond the `f64` range is an error.
//! Numbers are converted with Rust's correctly rounded `f64` parser (not `serde_json`'s
//! default, which can be off by one unit in the last place), so files round-trip bit-exactly.
//!
//! # Writing
//!
//! [`to_csv`] writes the header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN` and LF line
//! endings; [`to_json`] writes the schema above with one sample per line. Numbers are written
//! in Rust's shortest round-trip form (`{}`; `{:e}` for magnitudes below 1e-5 or from 1e16 up,
//! which avoids hundreds of zeros), so `parse_csv(&to_csv(&d))` and `parse_json(&to_json(&d))`
//! reproduce every value bit for bit. The derivative sources are not stored in the files: a
//! file read back reports all its columns as measured.
//!
//! # Numerical differentiation
//!
//! When `qd` is absent it is estimated from `q` and `t`; when `qdd` is absent it is estimated
//! by differentiating `qd` (the measured one, or the estimate, so from `q` it is the same
//! operator applied twice). The operator is the second-order three-point finite difference for
//! non-uniform spacing: central (Lagrange) in the interior and one-sided three-point at the
//! first and last sample; it is exact for quadratics and `O(h²)` accurate (see the formulas
//! in the source of `diff.rs`). Applied twice, the interior stencil for `qdd` spans five
//! samples, which damps sample-to-sample noise more than the three-point second difference.
//! The choice is recorded as [`DerivativeSource::FiniteDifference`] and stated in the
//! [`DatasetSummary`].
//!
//! # Fingerprint
//!
//! [`Dataset::fingerprint`] is FNV-1a 64 over the bytes of: the tag `jouleplan-dataset-v1`,
//! the joint and sample counts (u64 little-endian), then the IEEE-754 bit patterns
//! (little-endian) of all `t`, then all `q`, `qd`, `qdd` and `tau` values in storage order;
//! written as 16 lower-case hex digits. It depends only on the values (so `0.0` and `-0.0`
//! differ), not on the derivative sources, and survives a CSV or JSON round trip.

mod csv_io;
mod diff;
mod error;
mod json_io;
pub mod simulate;

use std::fmt;
use std::ops::Range;
use std::path::Path;

use serde::Serialize;

pub use csv_io::{parse_csv, to_csv, write_csv};
pub use error::{Column, DatasetError, Location, MAX_COLUMN_NAME, MAX_NAMED_COLUMNS};
pub use json_io::{parse_json, to_json, write_json};
pub use simulate::{
    CycleConfig, ExcitationLimits, ExcitationTrajectory, SimulationConfig, simulate, simulate_robot,
};

/// The minimum number of samples of a [`Dataset`]. Ten samples are enough for the three-point
/// differentiation stencils and far fewer than any identification needs, so the limit only
/// rejects inputs that are certainly truncated.
pub const MIN_SAMPLES: usize = 10;

/// The signal a derivative was estimated from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Signal {
    /// Joint positions.
    Q,
    /// Joint velocities.
    Qd,
}

/// Where a dataset's velocities or accelerations come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum DerivativeSource {
    /// Read from the input (CSV columns, JSON fields, [`Dataset::new`] arguments).
    Measured,
    /// Exact derivatives of the simulated excitation series.
    Analytic,
    /// Estimated from `from` (and `t`) by the second-order three-point finite differences for
    /// non-uniform spacing (central in the interior, one-sided at the ends). For `qdd` from
    /// [`Signal::Q`] the operator is applied twice (i.e. to the `qd` estimate).
    FiniteDifference {
        /// The differentiated signal.
        from: Signal,
    },
}

const FD_METHOD: &str = "second-order finite differences for non-uniform spacing \
     (central three-point in the interior, one-sided three-point at the ends)";

impl DerivativeSource {
    /// A one-line description, e.g. `estimated by second-order finite differences ... from q
    /// and t`.
    pub fn describe(&self, quantity: &str) -> String {
        match self {
            DerivativeSource::Measured => format!("{quantity} measured"),
            DerivativeSource::Analytic => {
                format!("{quantity} analytic (exact derivative of the excitation series)")
            }
            DerivativeSource::FiniteDifference { from: Signal::Qd } => {
                format!("{quantity} estimated by {FD_METHOD} from qd and t")
            }
            DerivativeSource::FiniteDifference { from: Signal::Q } if quantity == "qdd" => {
                format!("{quantity} estimated by {FD_METHOD} applied twice, from q and t")
            }
            DerivativeSource::FiniteDifference { from: Signal::Q } => {
                format!("{quantity} estimated by {FD_METHOD} from q and t")
            }
        }
    }

    /// Whether the values were estimated numerically.
    pub fn is_estimated(&self) -> bool {
        matches!(self, DerivativeSource::FiniteDifference { .. })
    }
}

/// One sample's values, borrowed from a [`Dataset`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRef<'a> {
    /// Time (s).
    pub t: f64,
    /// Joint positions (rad).
    pub q: &'a [f64],
    /// Joint velocities (rad/s).
    pub qd: &'a [f64],
    /// Joint accelerations (rad/s²).
    pub qdd: &'a [f64],
    /// Joint torques (N·m).
    pub tau: &'a [f64],
}

/// A validated time series of robot samples (see the [module documentation](self)).
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    joints: usize,
    t: Vec<f64>,
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    tau: Vec<f64>,
    qd_source: DerivativeSource,
    qdd_source: DerivativeSource,
}

/// Unvalidated columns on their way to a [`Dataset`].
pub(crate) struct Parts {
    pub joints: usize,
    pub t: Vec<f64>,
    pub q: Vec<f64>,
    pub qd: Option<Vec<f64>>,
    pub qdd: Option<Vec<f64>>,
    pub tau: Vec<f64>,
}

fn check_column(
    quantity: &'static str,
    values: &[f64],
    samples: usize,
    joints: usize,
) -> Result<(), DatasetError> {
    if values.len() != samples * joints {
        return Err(DatasetError::LengthMismatch {
            quantity,
            len: values.len(),
            expected: samples * joints,
        });
    }
    if let Some(k) = values.iter().position(|v| !v.is_finite()) {
        return Err(DatasetError::NonFinite {
            at: Location::Sample {
                sample: k / joints,
                quantity,
                joint: Some(k % joints),
            },
            value: values[k].to_string(),
        });
    }
    Ok(())
}

fn check_estimate(
    quantity: &'static str,
    values: &[f64],
    joints: usize,
) -> Result<(), DatasetError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(k) => Err(DatasetError::DerivativeOverflow {
            at: Location::Sample {
                sample: k / joints,
                quantity,
                joint: Some(k % joints),
            },
        }),
        None => Ok(()),
    }
}

impl Dataset {
    /// Builds a dataset from row-major columns (`samples × joints` values each; `t` has one value
    /// per sample). `qd`/`qdd` given are recorded as [`DerivativeSource::Measured`]; absent ones
    /// are estimated as described in the [module documentation](self).
    pub fn new(
        joints: usize,
        t: Vec<f64>,
        q: Vec<f64>,
        qd: Option<Vec<f64>>,
        qdd: Option<Vec<f64>>,
        tau: Vec<f64>,
    ) -> Result<Self, DatasetError> {
        Self::build(
            Parts {
                joints,
                t,
                q,
                qd,
                qdd,
                tau,
            },
            DerivativeSource::Measured,
        )
    }

    /// Validates `parts`; given derivatives get the source `given`, absent ones are estimated.
    pub(crate) fn build(parts: Parts, given: DerivativeSource) -> Result<Self, DatasetError> {
        let Parts {
            joints,
            t,
            q,
            qd,
            qdd,
            tau,
        } = parts;
        if joints == 0 {
            return Err(DatasetError::NoJoints {
                at: Location::Sample {
                    sample: 0,
                    quantity: "q",
                    joint: None,
                },
            });
        }
        let samples = t.len();
        if let Some(k) = t.iter().position(|v| !v.is_finite()) {
            return Err(DatasetError::NonFinite {
                at: Location::Sample {
                    sample: k,
                    quantity: "t",
                    joint: None,
                },
                value: t[k].to_string(),
            });
        }
        if let Some(k) = (1..samples).find(|&k| t[k] <= t[k - 1]) {
            return Err(DatasetError::NonIncreasingTime {
                at: Location::Sample {
                    sample: k,
                    quantity: "t",
                    joint: None,
                },
                t: t[k],
                previous: t[k - 1],
            });
        }
        check_column("q", &q, samples, joints)?;
        check_column("tau", &tau, samples, joints)?;
        if let Some(qd) = &qd {
            check_column("qd", qd, samples, joints)?;
        }
        if let Some(qdd) = &qdd {
            check_column("qdd", qdd, samples, joints)?;
        }
        if samples < MIN_SAMPLES {
            return Err(DatasetError::TooFewSamples {
                found: samples,
                min: MIN_SAMPLES,
            });
        }
        let (qd, qd_source) = match qd {
            Some(qd) => (qd, given),
            None => {
                let qd = diff::differentiate(&t, &q, joints);
                check_estimate("qd", &qd, joints)?;
                (qd, DerivativeSource::FiniteDifference { from: Signal::Q })
            }
        };
        let (qdd, qdd_source) = match qdd {
            Some(qdd) => (qdd, given),
            None => {
                let qdd = diff::differentiate(&t, &qd, joints);
                check_estimate("qdd", &qdd, joints)?;
                let from = if qd_source.is_estimated() {
                    Signal::Q
                } else {
                    Signal::Qd
                };
                (qdd, DerivativeSource::FiniteDifference { from })
            }
        };
        Ok(Dataset {
            joints,
            t,
            q,
            qd,
            qdd,
            tau,
            qd_source,
            qdd_source,
        })
    }

    /// Number of samples (at least [`MIN_SAMPLES`]).
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Always `false`: a dataset has at least [`MIN_SAMPLES`] samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Number of joints (at least 1).
    pub fn joints(&self) -> usize {
        self.joints
    }

    /// Sample times (s), strictly increasing.
    pub fn t(&self) -> &[f64] {
        &self.t
    }

    fn row<'a>(&self, values: &'a [f64], i: usize) -> &'a [f64] {
        &values[i * self.joints..(i + 1) * self.joints]
    }

    /// Sample `i`'s joint positions (rad). Panics if `i >= len()`.
    pub fn q(&self, i: usize) -> &[f64] {
        self.row(&self.q, i)
    }

    /// Sample `i`'s joint velocities (rad/s). Panics if `i >= len()`.
    pub fn qd(&self, i: usize) -> &[f64] {
        self.row(&self.qd, i)
    }

    /// Sample `i`'s joint accelerations (rad/s²). Panics if `i >= len()`.
    pub fn qdd(&self, i: usize) -> &[f64] {
        self.row(&self.qdd, i)
    }

    /// Sample `i`'s joint torques (N·m). Panics if `i >= len()`.
    pub fn tau(&self, i: usize) -> &[f64] {
        self.row(&self.tau, i)
    }

    /// Sample `i`. Panics if `i >= len()`.
    pub fn sample(&self, i: usize) -> SampleRef<'_> {
        SampleRef {
            t: self.t[i],
            q: self.q(i),
            qd: self.qd(i),
            qdd: self.qdd(i),
            tau: self.tau(i),
        }
    }

    /// All samples in time order.
    pub fn samples(&self) -> impl ExactSizeIterator<Item = SampleRef<'_>> + '_ {
        (0..self.len()).map(|i| self.sample(i))
    }

    /// All positions, row-major (samples × joints).
    pub fn q_flat(&self) -> &[f64] {
        &self.q
    }

    /// All velocities, row-major (samples × joints).
    pub fn qd_flat(&self) -> &[f64] {
        &self.qd
    }

    /// All accelerations, row-major (samples × joints).
    pub fn qdd_flat(&self) -> &[f64] {
        &self.qdd
    }

    /// All torques, row-major (samples × joints).
    pub fn tau_flat(&self) -> &[f64] {
        &self.tau
    }

    /// Where the velocities come from.
    pub fn qd_source(&self) -> DerivativeSource {
        self.qd_source
    }

    /// Where the accelerations come from.
    pub fn qdd_source(&self) -> DerivativeSource {
        self.qdd_source
    }

    /// `t[last] - t[0]` (s).
    pub fn duration(&self) -> f64 {
        self.t[self.len() - 1] - self.t[0]
    }

    /// The samples `range` as a new dataset (values copied, sources kept; derivatives are not
    /// re-estimated). Fails if the range is out of bounds or shorter than [`MIN_SAMPLES`].
    pub fn slice(&self, range: Range<usize>) -> Result<Dataset, DatasetError> {
        if range.start > range.end || range.end > self.len() {
            return Err(DatasetError::InvalidRange {
                start: range.start,
                end: range.end,
                len: self.len(),
            });
        }
        if range.len() < MIN_SAMPLES {
            return Err(DatasetError::TooFewSamples {
                found: range.len(),
                min: MIN_SAMPLES,
            });
        }
        let n = self.joints;
        let rows = range.start * n..range.end * n;
        Ok(Dataset {
            joints: n,
            t: self.t[range].to_vec(),
            q: self.q[rows.clone()].to_vec(),
            qd: self.qd[rows.clone()].to_vec(),
            qdd: self.qdd[rows.clone()].to_vec(),
            tau: self.tau[rows].to_vec(),
            qd_source: self.qd_source,
            qdd_source: self.qdd_source,
        })
    }

    /// Checks the joint count against the robot's.
    pub fn expect_joints(&self, expected: usize) -> Result<(), DatasetError> {
        if self.joints == expected {
            Ok(())
        } else {
            Err(DatasetError::JointCountMismatch {
                at: Location::Sample {
                    sample: 0,
                    quantity: "q",
                    joint: None,
                },
                found: self.joints,
                expected,
            })
        }
    }

    /// FNV-1a 64 content hash as 16 hex digits (see the [module documentation](self)).
    pub fn fingerprint(&self) -> String {
        let mut h = Fnv1a::new();
        h.write(b"jouleplan-dataset-v1");
        h.write(&(self.joints as u64).to_le_bytes());
        h.write(&(self.len() as u64).to_le_bytes());
        for column in [&self.t, &self.q, &self.qd, &self.qdd, &self.tau] {
            for v in column.iter() {
                h.write(&v.to_bits().to_le_bytes());
            }
        }
        format!("{:016x}", h.finish())
    }

    /// Statistics of the dataset.
    pub fn summary(&self) -> DatasetSummary {
        let n = self.joints;
        let m = self.len();
        let ranges = |values: &[f64]| -> Vec<MinMax> {
            (0..n)
                .map(|j| {
                    let column = values.iter().skip(j).step_by(n);
                    column.fold(
                        MinMax {
                            min: f64::INFINITY,
                            max: f64::NEG_INFINITY,
                        },
                        |r, &v| MinMax {
                            min: r.min.min(v),
                            max: r.max.max(v),
                        },
                    )
                })
                .collect()
        };
        let tau_std = (0..n)
            .map(|j| {
                let column = || self.tau.iter().skip(j).step_by(n);
                let mean = column().sum::<f64>() / m as f64;
                (column().map(|v| (v - mean).powi(2)).sum::<f64>() / m as f64).sqrt()
            })
            .collect();
        let steps = self.t.windows(2).map(|w| w[1] - w[0]);
        let time = TimeSpan {
            start: self.t[0],
            end: self.t[m - 1],
            duration: self.duration(),
            mean_period: self.duration() / (m - 1) as f64,
            min_period: steps.clone().fold(f64::INFINITY, f64::min),
            max_period: steps.fold(0.0, f64::max),
        };
        DatasetSummary {
            samples: m,
            joints: n,
            time,
            q: ranges(&self.q),
            qd: ranges(&self.qd),
            qdd: ranges(&self.qdd),
            tau: ranges(&self.tau),
            tau_std,
            qd_source: self.qd_source,
            qdd_source: self.qdd_source,
            derivatives: describe_derivatives(self.qd_source, self.qdd_source),
            fingerprint: self.fingerprint(),
        }
    }
}

fn describe_derivatives(qd: DerivativeSource, qdd: DerivativeSource) -> String {
    use DerivativeSource::*;
    match (qd, qdd) {
        (Measured, Measured) => "qd, qdd measured".to_string(),
        (Analytic, Analytic) => {
            "qd, qdd analytic (exact derivatives of the excitation series)".to_string()
        }
        (FiniteDifference { from: Signal::Q }, FiniteDifference { from: Signal::Q }) => format!(
            "qd, qdd estimated by {FD_METHOD} from q and t (qdd by differentiating the qd estimate)"
        ),
        _ => format!("{}; {}", qd.describe("qd"), qdd.describe("qdd")),
    }
}

/// FNV-1a, 64 bit.
struct Fnv1a(u64);

impl Fnv1a {
    fn new() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

/// Minimum and maximum of one joint's values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MinMax {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

/// The time axis of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeSpan {
    /// First sample time (s).
    pub start: f64,
    /// Last sample time (s).
    pub end: f64,
    /// `end - start` (s).
    pub duration: f64,
    /// `duration / (samples - 1)` (s).
    pub mean_period: f64,
    /// Smallest time step (s).
    pub min_period: f64,
    /// Largest time step (s).
    pub max_period: f64,
}

/// Statistics of a [`Dataset`] ([`Dataset::summary`]). Per-joint vectors are indexed by joint.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetSummary {
    /// Number of samples.
    pub samples: usize,
    /// Number of joints.
    pub joints: usize,
    /// The time axis.
    pub time: TimeSpan,
    /// Per-joint range of the positions.
    pub q: Vec<MinMax>,
    /// Per-joint range of the velocities.
    pub qd: Vec<MinMax>,
    /// Per-joint range of the accelerations.
    pub qdd: Vec<MinMax>,
    /// Per-joint range of the torques.
    pub tau: Vec<MinMax>,
    /// Per-joint standard deviation of the torques (population, divided by the sample count).
    pub tau_std: Vec<f64>,
    /// Where the velocities come from.
    pub qd_source: DerivativeSource,
    /// Where the accelerations come from.
    pub qdd_source: DerivativeSource,
    /// The derivative sources in words, e.g. `qd, qdd estimated by ... from q and t`.
    pub derivatives: String,
    /// [`Dataset::fingerprint`].
    pub fingerprint: String,
}

impl fmt::Display for DatasetSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} samples, {} joints, fingerprint {}",
            self.samples, self.joints, self.fingerprint
        )?;
        writeln!(
            f,
            "t: {} .. {} s ({} s, mean period {} s, min {} s, max {} s)",
            self.time.start,
            self.time.end,
            self.time.duration,
            self.time.mean_period,
            self.time.min_period,
            self.time.max_period
        )?;
        writeln!(f, "{}", self.derivatives)?;
        writeln!(
            f,
            "{:>5} {:>23} {:>23} {:>23} {:>23} {:>11}",
            "joint", "q [rad]", "qd [rad/s]", "qdd [rad/s²]", "tau [N·m]", "std tau"
        )?;
        let range = |r: &MinMax| format!("{:.4} .. {:.4}", r.min, r.max);
        for j in 0..self.joints {
            writeln!(
                f,
                "{:>5} {:>23} {:>23} {:>23} {:>23} {:>11.4}",
                j + 1,
                range(&self.q[j]),
                range(&self.qd[j]),
                range(&self.qdd[j]),
                range(&self.tau[j]),
                self.tau_std[j]
            )?;
        }
        Ok(())
    }
}

/// A file format of datasets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// The CSV format.
    Csv,
    /// The JSON format.
    Json,
}

impl Format {
    /// The format named by a path's extension (`.csv`, `.json`, any case).
    pub fn from_path(path: &Path) -> Result<Format, DatasetError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("csv") => Ok(Format::Csv),
            Some("json") => Ok(Format::Json),
            _ => Err(DatasetError::UnknownFormat {
                path: path.to_path_buf(),
            }),
        }
    }

    /// Parses `text` in this format.
    pub fn parse(
        self,
        text: &str,
        expected_joints: Option<usize>,
    ) -> Result<Dataset, DatasetError> {
        match self {
            Format::Csv => parse_csv(text, expected_joints),
            Format::Json => parse_json(text, expected_joints),
        }
    }

    /// Writes `dataset` in this format.
    pub fn write(self, dataset: &Dataset) -> String {
        match self {
            Format::Csv => to_csv(dataset),
            Format::Json => to_json(dataset),
        }
    }
}

/// Reads a dataset file, the format chosen by the extension ([`Format::from_path`]).
pub fn load(path: &Path, expected_joints: Option<usize>) -> Result<Dataset, DatasetError> {
    let format = Format::from_path(path)?;
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    format.parse(&text, expected_joints)
}

/// Writes a dataset file, the format chosen by the extension ([`Format::from_path`]).
pub fn save(dataset: &Dataset, path: &Path) -> Result<(), DatasetError> {
    let format = Format::from_path(path)?;
    std::fs::write(path, format.write(dataset)).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Formats a finite `f64` in shortest round-trip form: `{}`, or `{:e}` for magnitudes below
/// 1e-5 or from 1e16 up.
pub(crate) fn fmt_f64(out: &mut String, x: f64) {
    use std::fmt::Write;
    let a = x.abs();
    // Writing to a String cannot fail.
    let _ = if a == 0.0 || (1e-5..1e16).contains(&a) {
        write!(out, "{x}")
    } else {
        write!(out, "{x:e}")
    };
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small 2-joint dataset with given qd/qdd.
    pub(crate) fn sample_dataset() -> Dataset {
        let m = 12;
        let t: Vec<f64> = (0..m).map(|k| k as f64 * 0.25).collect();
        let mut q = Vec::new();
        let mut qd = Vec::new();
        let mut qdd = Vec::new();
        let mut tau = Vec::new();
        for &x in &t {
            q.extend([x.sin(), 0.5 * x]);
            qd.extend([x.cos(), 0.5]);
            qdd.extend([-x.sin(), 0.0]);
            tau.extend([2.0 * x.sin() + 0.1, -x]);
        }
        Dataset::new(2, t, q, Some(qd), Some(qdd), tau).unwrap()
    }

    #[test]
    fn accessors() {
        let d = sample_dataset();
        assert_eq!(d.len(), 12);
        assert!(!d.is_empty());
        assert_eq!(d.joints(), 2);
        assert_eq!(d.t()[3], 0.75);
        assert_eq!(d.q(3), &[0.75f64.sin(), 0.375]);
        assert_eq!(d.qd(3), &[0.75f64.cos(), 0.5]);
        assert_eq!(d.qdd(3), &[-(0.75f64.sin()), 0.0]);
        assert_eq!(d.tau(3), &[2.0 * 0.75f64.sin() + 0.1, -0.75]);
        assert_eq!(d.samples().len(), 12);
        assert_eq!(d.sample(3).q, d.q(3));
        assert_eq!(d.q_flat().len(), 24);
        assert_eq!(d.duration(), 2.75);
        assert_eq!(d.qd_source(), DerivativeSource::Measured);
        assert!(d.expect_joints(2).is_ok());
        assert!(matches!(
            d.expect_joints(6),
            Err(DatasetError::JointCountMismatch {
                found: 2,
                expected: 6,
                ..
            })
        ));
    }

    #[test]
    fn new_rejects_invalid_columns() {
        let t: Vec<f64> = (0..10).map(f64::from).collect();
        let ok = vec![0.0; 10];
        let e = Dataset::new(0, t.clone(), vec![], None, None, vec![]).unwrap_err();
        assert!(matches!(e, DatasetError::NoJoints { .. }));
        let e = Dataset::new(1, t.clone(), vec![0.0; 9], None, None, ok.clone()).unwrap_err();
        assert!(matches!(
            e,
            DatasetError::LengthMismatch {
                quantity: "q",
                len: 9,
                expected: 10
            }
        ));
        let mut bad = ok.clone();
        bad[4] = f64::NAN;
        let e = Dataset::new(1, t.clone(), ok.clone(), None, None, bad).unwrap_err();
        assert!(matches!(e, DatasetError::NonFinite { .. }));
        assert!(e.to_string().contains("sample 4"), "{e}");
        assert!(e.to_string().contains("tau[0]"), "{e}");
        let mut tt = t.clone();
        tt[6] = 5.0;
        let e = Dataset::new(1, tt, ok.clone(), None, None, ok.clone()).unwrap_err();
        assert!(matches!(e, DatasetError::NonIncreasingTime { .. }));
        assert!(
            e.to_string()
                .contains("t = 5 is not greater than previous t = 5"),
            "{e}"
        );
        let e =
            Dataset::new(1, t[..9].to_vec(), vec![0.0; 9], None, None, vec![0.0; 9]).unwrap_err();
        assert!(matches!(
            e,
            DatasetError::TooFewSamples {
                found: 9,
                min: MIN_SAMPLES
            }
        ));
    }

    #[test]
    fn tiny_time_steps_make_an_overflow_error_not_infinite_derivatives() {
        let t: Vec<f64> = (0..10).map(|k| k as f64 * 1e-310).collect();
        let q: Vec<f64> = (0..10).map(|k| k as f64 * 1e300).collect();
        let e = Dataset::new(1, t, q, None, None, vec![0.0; 10]).unwrap_err();
        assert!(matches!(e, DatasetError::DerivativeOverflow { .. }), "{e}");
    }

    #[test]
    fn missing_derivatives_are_estimated_and_reported() {
        let d = sample_dataset();
        let est = Dataset::new(
            2,
            d.t().to_vec(),
            d.q_flat().to_vec(),
            None,
            None,
            d.tau_flat().to_vec(),
        )
        .unwrap();
        assert_eq!(
            est.qd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Q }
        );
        assert_eq!(
            est.qdd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Q }
        );
        // Joint 2 is linear in t: exact.
        for i in 0..est.len() {
            assert!((est.qd(i)[1] - 0.5).abs() < 1e-12);
            assert!(est.qdd(i)[1].abs() < 1e-10);
            // Joint 1 is sin t sampled at 0.25 s: second-order accurate.
            assert!((est.qd(i)[0] - d.qd(i)[0]).abs() < 0.03, "i = {i}");
        }
        let s = est.summary();
        assert!(
            s.derivatives
                .starts_with("qd, qdd estimated by second-order finite differences")
        );
        assert!(s.derivatives.contains("from q and t"));

        let from_qd = Dataset::new(
            2,
            d.t().to_vec(),
            d.q_flat().to_vec(),
            Some(d.qd_flat().to_vec()),
            None,
            d.tau_flat().to_vec(),
        )
        .unwrap();
        assert_eq!(from_qd.qd_source(), DerivativeSource::Measured);
        assert_eq!(
            from_qd.qdd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Qd }
        );
        let s = from_qd.summary();
        assert!(
            s.derivatives.starts_with("qd measured; qdd estimated"),
            "{}",
            s.derivatives
        );
        assert!(s.derivatives.contains("from qd and t"));
    }

    #[test]
    fn summary_statistics() {
        let d = sample_dataset();
        let s = d.summary();
        assert_eq!((s.samples, s.joints), (12, 2));
        assert_eq!(s.time.start, 0.0);
        assert_eq!(s.time.end, 2.75);
        assert!((s.time.mean_period - 0.25).abs() < 1e-15);
        assert_eq!(
            s.q[1],
            MinMax {
                min: 0.0,
                max: 1.375
            }
        );
        assert_eq!(
            s.tau[1],
            MinMax {
                min: -2.75,
                max: 0.0
            }
        );
        // tau2 = -t, t uniform on 0..2.75 in 12 steps: population std = 0.25 * sqrt((12²-1)/12).
        let expected = 0.25 * ((144.0 - 1.0) / 12.0f64).sqrt();
        assert!((s.tau_std[1] - expected).abs() < 1e-12);
        assert_eq!(s.derivatives, "qd, qdd measured");
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["qd_source"]["kind"], "measured");
        assert_eq!(json["q"][1]["max"], 1.375);
        let text = s.to_string();
        assert!(text.contains("12 samples, 2 joints"));
    }

    #[test]
    fn fnv1a_test_vectors() {
        let hash = |b: &[u8]| {
            let mut h = Fnv1a::new();
            h.write(b);
            h.finish()
        };
        assert_eq!(hash(b""), 0xcbf29ce484222325);
        assert_eq!(hash(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(hash(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn fingerprint_is_stable_and_content_sensitive() {
        let d = sample_dataset();
        let f = d.fingerprint();
        assert_eq!(f.len(), 16);
        assert_eq!(f, sample_dataset().fingerprint());
        let mut tau = d.tau_flat().to_vec();
        tau[5] = f64::from_bits(tau[5].to_bits() + 1);
        let e = Dataset::new(
            2,
            d.t().to_vec(),
            d.q_flat().to_vec(),
            Some(d.qd_flat().to_vec()),
            Some(d.qdd_flat().to_vec()),
            tau,
        )
        .unwrap();
        assert_ne!(e.fingerprint(), f);
    }

    #[test]
    fn fingerprint_golden_value() {
        // Exactly representable values; the expected hash was computed independently (a few
        // lines of Python over the documented byte layout). Changing it breaks provenance.
        let m = 10;
        let t: Vec<f64> = (0..m).map(|k| k as f64 * 0.25).collect();
        let (mut q, mut qd, mut qdd, mut tau) = (vec![], vec![], vec![], vec![]);
        for k in 0..m {
            q.extend([k as f64 * 0.5, -(k as f64)]);
            qd.extend([0.5, -1.0]);
            qdd.extend([0.0, -0.0]);
            tau.extend([1.5 * k as f64, 2f64.powi(-k)]);
        }
        let d = Dataset::new(2, t, q, Some(qd), Some(qdd), tau).unwrap();
        assert_eq!(d.fingerprint(), "e35cb91c6db32934");
    }

    #[test]
    fn slices() {
        let d = sample_dataset();
        let s = d.slice(1..11).unwrap();
        assert_eq!(s.len(), 10);
        assert_eq!(s.t()[0], 0.25);
        assert_eq!(s.tau(9), d.tau(10));
        assert!(matches!(
            d.slice(2..11),
            Err(DatasetError::TooFewSamples { found: 9, .. })
        ));
        let e = d.slice(5..13).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::InvalidRange {
                    start: 5,
                    end: 13,
                    len: 12
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn format_from_path() {
        assert_eq!(
            Format::from_path(Path::new("a/b.CSV")).unwrap(),
            Format::Csv
        );
        assert_eq!(
            Format::from_path(Path::new("b.json")).unwrap(),
            Format::Json
        );
        assert!(matches!(
            Format::from_path(Path::new("b.txt")),
            Err(DatasetError::UnknownFormat { .. })
        ));
    }

    #[test]
    fn f64_formatting_round_trips() {
        let mut s: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut specials = vec![
            0.0,
            -0.0,
            1e-5,
            9.99e-6,
            1e16,
            9.999999999999998e15,
            f64::MIN_POSITIVE,
            5e-324,
            f64::MAX,
            -f64::MAX,
            0.1,
            1.0 / 3.0,
        ];
        for _ in 0..20_000 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let x = f64::from_bits(s);
            if x.is_finite() {
                specials.push(x);
            }
            specials.push((s >> 11) as f64 / (1u64 << 53) as f64 * 20.0 - 10.0);
        }
        let mut out = String::new();
        for x in specials {
            out.clear();
            fmt_f64(&mut out, x);
            let y: f64 = out.parse().unwrap();
            assert_eq!(y.to_bits(), x.to_bits(), "{out}");
        }
    }
}
