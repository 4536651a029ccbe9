//! The error type of the dataset module and the [`Location`] of a problem in the input.

use std::fmt;
use std::path::PathBuf;

/// A column of a CSV header: its 1-based number and its name as written in the header
/// (whitespace trimmed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Column {
    /// 1-based column number.
    pub number: usize,
    /// The header name (trimmed, original case).
    pub name: String,
}

impl fmt::Display for Column {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "column {} ({:?})", self.number, self.name)
    }
}

/// Where in the input a problem was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A CSV input: the 1-based physical line and, when the problem is in one field, its column.
    Csv {
        /// 1-based physical line number (CR LF and LF line endings both count one line).
        line: usize,
        /// The offending field's column, when the problem is in one field.
        column: Option<Column>,
    },
    /// A JSON input: `samples[sample].field` (and `[index]` into the field's array).
    Json {
        /// 0-based index into the `samples` array.
        sample: usize,
        /// The field of the sample object (`t`, `q`, `qd`, `qdd`, `tau`).
        field: &'static str,
        /// 0-based index into the field's array, when the problem is in one element.
        index: Option<usize>,
    },
    /// In-memory data ([`Dataset::new`](super::Dataset::new), the simulator).
    Sample {
        /// 0-based sample index.
        sample: usize,
        /// The quantity (`t`, `q`, `qd`, `qdd`, `tau`).
        quantity: &'static str,
        /// 0-based joint index, when the problem is in one joint's value.
        joint: Option<usize>,
    },
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Csv { line, column: None } => write!(f, "line {line}"),
            Location::Csv {
                line,
                column: Some(column),
            } => write!(f, "line {line}, {column}"),
            Location::Json {
                sample,
                field,
                index: None,
            } => write!(f, "samples[{sample}].{field}"),
            Location::Json {
                sample,
                field,
                index: Some(index),
            } => write!(f, "samples[{sample}].{field}[{index}]"),
            Location::Sample {
                sample,
                quantity,
                joint: None,
            } => write!(f, "sample {sample} (0-based), {quantity}"),
            Location::Sample {
                sample,
                quantity,
                joint: Some(joint),
            } => write!(f, "sample {sample} (0-based), {quantity}[{joint}]"),
        }
    }
}

/// The most unknown columns an error names, and the longest name it repeats.
pub const MAX_NAMED_COLUMNS: usize = 8;
pub const MAX_COLUMN_NAME: usize = 64;

fn more(named: usize, total: usize) -> String {
    if total > named {
        format!(" and {} more", total - named)
    } else {
        String::new()
    }
}

fn list_columns(columns: &[Column]) -> String {
    columns
        .iter()
        .map(Column::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

fn presence(present: bool) -> &'static str {
    if present { "present" } else { "missing" }
}

/// Everything that can go wrong when building, reading or simulating a [`Dataset`](super::Dataset).
///
/// Every variant that concerns one place of the input carries a [`Location`] (or a CSV line) and
/// its message names it.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The input is empty (or holds only whitespace).
    #[error("empty input: {what}")]
    EmptyInput {
        /// What was expected.
        what: &'static str,
    },
    /// A CSV line could not be split into fields.
    #[error("line {line}: {message}")]
    CsvSyntax {
        /// 1-based line number.
        line: usize,
        /// What the CSV reader reported.
        message: String,
    },
    /// A JSON syntax or schema error (unknown field, missing field, wrong type, NaN literal,
    /// number out of range, ...), as reported by `serde_json`.
    #[error("JSON line {line}, column {column}: {message}")]
    Json {
        /// 1-based line number.
        line: usize,
        /// 1-based column (character) number.
        column: usize,
        /// What `serde_json` reported.
        message: String,
    },
    /// CSV header columns that are not `t`, `qK`, `qdK`, `qddK` or `tauK`.
    #[error(
        "line {line}: unknown column(s) {}{}; expected t, q1..qN, qd1..qdN, qdd1..qdN, tau1..tauN",
        list_columns(columns),
        more(columns.len(), *total)
    )]
    UnknownColumns {
        /// Header line.
        line: usize,
        /// The first unknown columns (at most [`MAX_NAMED_COLUMNS`], names cut to
        /// [`MAX_COLUMN_NAME`] characters): an error never repeats its input without bound.
        columns: Vec<Column>,
        /// How many columns are unknown in all.
        total: usize,
    },
    /// A CSV header with more columns than any robot's dataset can have.
    #[error("line {line}: the header has {found} columns, at most {max} are allowed")]
    TooManyColumns {
        /// Header line.
        line: usize,
        found: usize,
        max: usize,
    },
    /// A CSV header names the same column twice (names compare case-insensitively).
    #[error("line {line}: duplicate column {name:?} (columns {first} and {second})")]
    DuplicateColumn {
        /// Header line.
        line: usize,
        /// The duplicated name (as written the second time).
        name: String,
        /// 1-based number of the first occurrence.
        first: usize,
        /// 1-based number of the second occurrence.
        second: usize,
    },
    /// Required CSV columns (`t`, the `q` columns, the `tau` columns) are absent.
    #[error("line {line}: missing column(s): {}", missing.join(", "))]
    MissingColumns {
        /// Header line.
        line: usize,
        /// What is missing, e.g. `t` or `tau1..tauN`.
        missing: Vec<String>,
    },
    /// The joint columns of one quantity are not numbered `1..N` without gaps.
    #[error(
        "line {line}: {quantity} columns must be numbered {quantity}1..{quantity}N without gaps, \
         but {quantity}{missing} is missing while {quantity}{highest} is present"
    )]
    JointGap {
        /// Header line.
        line: usize,
        /// `q`, `qd`, `qdd` or `tau`.
        quantity: &'static str,
        /// The first missing joint number (1-based).
        missing: usize,
        /// The highest joint number present (1-based).
        highest: usize,
    },
    /// A quantity has a different number of joints than `q`.
    #[error(
        "{at}: {quantity} has {found} joint value(s), but q has {expected} (every quantity needs one value per joint)"
    )]
    InconsistentJoints {
        /// Where.
        at: Location,
        /// `q`, `qd`, `qdd` or `tau`.
        quantity: &'static str,
        /// Joint values found.
        found: usize,
        /// Joint values expected (the joint count of `q`).
        expected: usize,
    },
    /// The data has a different joint count than the caller (the robot) expects.
    #[error("{at}: the data has {found} joint(s), but the robot has {expected}")]
    JointCountMismatch {
        /// Where the joint count was read (the CSV header, `samples[0].q`, ...).
        at: Location,
        /// Joint count of the data.
        found: usize,
        /// Expected joint count.
        expected: usize,
    },
    /// The data has no joint at all.
    #[error("{at}: a dataset needs at least one joint")]
    NoJoints {
        /// Where.
        at: Location,
    },
    /// A CSV data line has a different number of fields than the header.
    #[error(
        "line {line} has {fields} field(s), but the header (line {header_line}) has {expected}"
    )]
    RaggedRow {
        /// 1-based line number.
        line: usize,
        /// Fields on that line.
        fields: usize,
        /// Fields in the header.
        expected: usize,
        /// The header's line.
        header_line: usize,
    },
    /// A blank line before the last data line of a CSV input.
    #[error("line {line} is blank; blank lines are only allowed after the last data line")]
    BlankLine {
        /// 1-based line number.
        line: usize,
    },
    /// An empty field where a number is required.
    #[error("{at}: empty value, a number is required")]
    EmptyValue {
        /// Where.
        at: Location,
    },
    /// A field that does not parse as a number.
    #[error("{at}: cannot parse {value:?} as a number ({reason})")]
    InvalidNumber {
        /// Where.
        at: Location,
        /// The text (trimmed).
        value: String,
        /// The float parser's complaint.
        reason: String,
    },
    /// A NaN or infinite value (any spelling the float parser accepts, or a number too large
    /// for `f64`).
    #[error(
        "{at}: non-finite value {value:?} (NaN, infinities and out-of-range numbers are not allowed)"
    )]
    NonFinite {
        /// Where.
        at: Location,
        /// The text, or the value formatted.
        value: String,
    },
    /// A finite-difference estimate overflowed (time steps too small for the data).
    #[error(
        "{at}: the finite-difference estimate is not finite (time steps too small for the values?)"
    )]
    DerivativeOverflow {
        /// Where (quantity `qd` or `qdd`).
        at: Location,
    },
    /// Time is not strictly increasing.
    #[error("{at}: t = {t} is not greater than previous t = {previous}")]
    NonIncreasingTime {
        /// Where.
        at: Location,
        /// This sample's time.
        t: f64,
        /// The previous sample's time.
        previous: f64,
    },
    /// Fewer than [`MIN_SAMPLES`](super::MIN_SAMPLES) samples.
    #[error("too few samples: {found}, at least {min} are required")]
    TooFewSamples {
        /// Samples found.
        found: usize,
        /// The minimum.
        min: usize,
    },
    /// In-memory data whose column vector length is not samples × joints.
    #[error("{quantity} has {len} values, expected {expected} (samples × joints)")]
    LengthMismatch {
        /// `q`, `qd`, `qdd` or `tau`.
        quantity: &'static str,
        /// Its length.
        len: usize,
        /// samples × joints.
        expected: usize,
    },
    /// A sample range outside the dataset ([`Dataset::slice`](super::Dataset::slice)).
    #[error("sample range {start}..{end} is not within the dataset's {len} samples")]
    InvalidRange {
        /// Range start.
        start: usize,
        /// Range end (exclusive).
        end: usize,
        /// The dataset's sample count.
        len: usize,
    },
    /// An optional JSON field (`qd`, `qdd`) given for some samples but not for others.
    #[error(
        "samples[{sample}].{field} is {}, but it is {} in samples[0]; {field} must be given for all samples or for none",
        presence(*present),
        presence(!*present)
    )]
    MixedOptional {
        /// 0-based sample index.
        sample: usize,
        /// `qd` or `qdd`.
        field: &'static str,
        /// Whether the field is present in that sample.
        present: bool,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A file name whose extension is neither `.csv` nor `.json`.
    #[error("{}: unknown dataset format (expected a .csv or .json extension)", path.display())]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// An invalid [`SimulationConfig`](super::SimulationConfig) setting.
    #[error("invalid simulation setting {field} = {value}: {reason}")]
    InvalidConfig {
        /// The field name.
        field: &'static str,
        /// Its value, formatted.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// Invalid [`ExcitationLimits`](super::ExcitationLimits) (or excitation coefficients).
    #[error("invalid excitation limits{}: {reason}", joint.map(|j| format!(" for joint q{}", j + 1)).unwrap_or_default())]
    InvalidLimits {
        /// 0-based joint index, when one joint is at fault.
        joint: Option<usize>,
        /// Why.
        reason: String,
    },
    /// The robot has no known dynamics, so it cannot be simulated.
    #[error(
        "robot {robot:?} has no known_dynamics: only a robot with masses and inertias can be simulated"
    )]
    NoKnownDynamics {
        /// The robot's name.
        robot: String,
    },
}
