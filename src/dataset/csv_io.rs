//! The CSV format (see the [module documentation](super)).

use std::collections::HashMap;
use std::io;

use super::{
    Column, Dataset, DatasetError, DerivativeSource, Location, MAX_COLUMN_NAME, MAX_NAMED_COLUMNS,
    Parts, fmt_f64,
};

/// The most columns a CSV header may have: `t` and four quantities of the largest robot, with
/// room to spare for a few unknown ones to be named.
pub const MAX_COLUMNS: usize = 1 + 4 * crate::robot::MAX_JOINTS + 64;

/// The quantity of a joint column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Quantity {
    Q,
    Qd,
    Qdd,
    Tau,
}

impl Quantity {
    const ALL: [Quantity; 4] = [Quantity::Q, Quantity::Qd, Quantity::Qdd, Quantity::Tau];

    fn name(self) -> &'static str {
        match self {
            Quantity::Q => "q",
            Quantity::Qd => "qd",
            Quantity::Qdd => "qdd",
            Quantity::Tau => "tau",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// What a header column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kind {
    T,
    /// Quantity and 0-based joint index.
    Joint(Quantity, usize),
}

/// Recognises `t`, `qK`, `qdK`, `qddK`, `tauK` (K ≥ 1 without leading zeros), any case.
fn column_kind(name: &str) -> Option<Kind> {
    let lower = name.to_ascii_lowercase();
    if lower == "t" {
        return Some(Kind::T);
    }
    // Longest prefixes first: "qdd1" must not be read as q + "dd1".
    for (prefix, quantity) in [
        ("qdd", Quantity::Qdd),
        ("qd", Quantity::Qd),
        ("tau", Quantity::Tau),
        ("q", Quantity::Q),
    ] {
        if let Some(digits) = lower.strip_prefix(prefix) {
            let canonical = !digits.is_empty()
                && !digits.starts_with('0')
                && digits.bytes().all(|b| b.is_ascii_digit());
            return match digits.parse::<usize>() {
                Ok(k) if canonical => Some(Kind::Joint(quantity, k - 1)),
                _ => None,
            };
        }
    }
    None
}

/// Splits one physical line into trimmed fields with the `csv` crate's quoting rules.
fn split_fields(line: &str, line_no: usize) -> Result<csv::StringRecord, DatasetError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(line.as_bytes());
    let mut record = csv::StringRecord::new();
    let syntax = |e: csv::Error| DatasetError::CsvSyntax {
        line: line_no,
        message: e.to_string(),
    };
    reader.read_record(&mut record).map_err(syntax)?;
    let mut extra = csv::StringRecord::new();
    if reader.read_record(&mut extra).map_err(syntax)? {
        return Err(DatasetError::CsvSyntax {
            line: line_no,
            message: "a carriage return inside the line splits it into two records".to_string(),
        });
    }
    Ok(record)
}

/// Parses a trimmed field as a finite number.
pub(crate) fn parse_number(text: &str, at: impl FnOnce() -> Location) -> Result<f64, DatasetError> {
    if text.is_empty() {
        return Err(DatasetError::EmptyValue { at: at() });
    }
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(DatasetError::NonFinite {
            at: at(),
            value: text.to_string(),
        }),
        Err(e) => Err(DatasetError::InvalidNumber {
            at: at(),
            value: text.to_string(),
            reason: e.to_string(),
        }),
    }
}

/// The validated header: for every field, what it holds; and the joint count.
struct Header {
    line: usize,
    names: Vec<String>,
    kinds: Vec<Kind>,
    /// 0-based index of the `t` column.
    t_column: usize,
    joints: usize,
    has_qd: bool,
    has_qdd: bool,
}

fn parse_header(
    record: &csv::StringRecord,
    line: usize,
    expected_joints: Option<usize>,
) -> Result<Header, DatasetError> {
    // Checked before anything is built per column: a header of millions of empty names must
    // cost no more than reading it.
    if record.len() > MAX_COLUMNS {
        return Err(DatasetError::TooManyColumns {
            line,
            found: record.len(),
            max: MAX_COLUMNS,
        });
    }
    let names: Vec<String> = record.iter().map(str::to_string).collect();
    let mut kinds = Vec::with_capacity(names.len());
    let mut unknown = Vec::new();
    let mut total_unknown = 0;
    for (i, name) in names.iter().enumerate() {
        match column_kind(name) {
            Some(kind) => kinds.push(kind),
            None => {
                total_unknown += 1;
                if unknown.len() < MAX_NAMED_COLUMNS {
                    unknown.push(Column {
                        number: i + 1,
                        name: name.chars().take(MAX_COLUMN_NAME).collect(),
                    });
                }
            }
        }
    }
    if !unknown.is_empty() {
        return Err(DatasetError::UnknownColumns {
            line,
            columns: unknown,
            total: total_unknown,
        });
    }
    let mut seen: HashMap<Kind, usize> = HashMap::new();
    for (i, kind) in kinds.iter().enumerate() {
        if let Some(first) = seen.insert(*kind, i + 1) {
            return Err(DatasetError::DuplicateColumn {
                line,
                name: names[i].clone(),
                first,
                second: i + 1,
            });
        }
    }
    // Joint indices present per quantity.
    let mut present: [Vec<usize>; 4] = Default::default();
    for kind in &kinds {
        if let Kind::Joint(quantity, j) = kind {
            present[quantity.index()].push(*j);
        }
    }
    let mut missing = Vec::new();
    let t_column = kinds.iter().position(|k| *k == Kind::T);
    if t_column.is_none() {
        missing.push("t".to_string());
    }
    for quantity in [Quantity::Q, Quantity::Tau] {
        if present[quantity.index()].is_empty() {
            let q = quantity.name();
            missing.push(format!("{q}1..{q}N"));
        }
    }
    if !missing.is_empty() {
        return Err(DatasetError::MissingColumns { line, missing });
    }
    let mut counts = [0usize; 4];
    for quantity in Quantity::ALL {
        let indices = &mut present[quantity.index()];
        indices.sort_unstable();
        // Sorted, distinct and starting at 0: contiguous iff the last equals len - 1.
        if let Some(&highest) = indices.last()
            && highest + 1 != indices.len()
        {
            let gap = (0..).zip(indices.iter()).find(|(k, j)| k != *j);
            let missing = gap.map_or(indices.len(), |(k, _)| k);
            return Err(DatasetError::JointGap {
                line,
                quantity: quantity.name(),
                missing: missing + 1,
                highest: highest + 1,
            });
        }
        counts[quantity.index()] = indices.len();
    }
    let joints = counts[Quantity::Q.index()];
    for quantity in [Quantity::Qd, Quantity::Qdd, Quantity::Tau] {
        let found = counts[quantity.index()];
        if found != 0 && found != joints {
            return Err(DatasetError::InconsistentJoints {
                at: Location::Csv { line, column: None },
                quantity: quantity.name(),
                found,
                expected: joints,
            });
        }
    }
    if let Some(expected) = expected_joints
        && expected != joints
    {
        return Err(DatasetError::JointCountMismatch {
            at: Location::Csv { line, column: None },
            found: joints,
            expected,
        });
    }
    Ok(Header {
        line,
        names,
        kinds,
        t_column: t_column.unwrap_or_default(),
        joints,
        has_qd: counts[Quantity::Qd.index()] > 0,
        has_qdd: counts[Quantity::Qdd.index()] > 0,
    })
}

fn is_blank(line: &str) -> bool {
    line.trim().is_empty()
}

/// Parses the CSV format (see the [module documentation](super)). With `expected_joints`, a
/// different joint count is an error.
pub fn parse_csv(text: &str, expected_joints: Option<usize>) -> Result<Dataset, DatasetError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    // Physical lines, 1-based numbers; a trailing "\r" belongs to the CR LF line ending.
    let lines: Vec<&str> = text
        .split('\n')
        .map(|l| l.strip_suffix('\r').unwrap_or(l))
        .collect();
    let Some(last) = lines.iter().rposition(|l| !is_blank(l)) else {
        return Err(DatasetError::EmptyInput {
            what: "expected a CSV header line",
        });
    };
    let lines = &lines[..=last];
    if let Some(i) = lines.iter().position(|l| is_blank(l)) {
        return Err(DatasetError::BlankLine { line: i + 1 });
    }
    let header_line = 1;
    // The width is bounded before the header is split into fields (which costs memory per
    // field): counted by delimiters, an upper bound when names quote commas.
    let width = lines[0].bytes().filter(|&b| b == b',').count() + 1;
    if width > MAX_COLUMNS {
        return Err(DatasetError::TooManyColumns {
            line: header_line,
            found: width,
            max: MAX_COLUMNS,
        });
    }
    let header = parse_header(
        &split_fields(lines[0], header_line)?,
        header_line,
        expected_joints,
    )?;
    let n = header.joints;
    let rows = lines.len() - 1;
    let mut t = Vec::with_capacity(rows);
    let mut columns: [Vec<f64>; 4] = Default::default();
    for quantity in Quantity::ALL {
        columns[quantity.index()] = Vec::with_capacity(rows * n);
    }
    for (i, line) in lines.iter().enumerate().skip(1) {
        let line_no = i + 1;
        let record = split_fields(line, line_no)?;
        if record.len() != header.kinds.len() {
            return Err(DatasetError::RaggedRow {
                line: line_no,
                fields: record.len(),
                expected: header.kinds.len(),
                header_line: header.line,
            });
        }
        // Absent quantities (qd, qdd) are filled too and dropped at the end.
        for column in columns.iter_mut() {
            column.resize(column.len() + n, 0.0);
        }
        let row_start = (i - 1) * n;
        let mut time = 0.0;
        for (c, (field, kind)) in record.iter().zip(&header.kinds).enumerate() {
            let at = || Location::Csv {
                line: line_no,
                column: Some(Column {
                    number: c + 1,
                    name: header.names[c].clone(),
                }),
            };
            let v = parse_number(field, at)?;
            match *kind {
                Kind::T => time = v,
                Kind::Joint(quantity, j) => columns[quantity.index()][row_start + j] = v,
            }
        }
        if let Some(&previous) = t.last()
            && time <= previous
        {
            let c = header.t_column;
            return Err(DatasetError::NonIncreasingTime {
                at: Location::Csv {
                    line: line_no,
                    column: Some(Column {
                        number: c + 1,
                        name: header.names[c].clone(),
                    }),
                },
                t: time,
                previous,
            });
        }
        t.push(time);
    }
    let [q, qd, qdd, tau] = columns;
    Dataset::build(
        Parts {
            joints: n,
            t,
            q,
            qd: header.has_qd.then_some(qd),
            qdd: header.has_qdd.then_some(qdd),
            tau,
        },
        DerivativeSource::Measured,
    )
}

/// Writes `dataset` in the CSV format: header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN`, LF line
/// endings, shortest round-trip numbers.
pub fn to_csv(dataset: &Dataset) -> String {
    let n = dataset.joints();
    let mut out = String::with_capacity(dataset.len() * (4 * n + 1) * 20);
    out.push('t');
    for quantity in Quantity::ALL {
        for j in 1..=n {
            out.push(',');
            out.push_str(quantity.name());
            out.push_str(&j.to_string());
        }
    }
    out.push('\n');
    for s in dataset.samples() {
        fmt_f64(&mut out, s.t);
        for values in [s.q, s.qd, s.qdd, s.tau] {
            for &v in values {
                out.push(',');
                fmt_f64(&mut out, v);
            }
        }
        out.push('\n');
    }
    out
}

/// Writes [`to_csv`]'s text to `writer`.
pub fn write_csv<W: io::Write>(dataset: &Dataset, mut writer: W) -> io::Result<()> {
    writer.write_all(to_csv(dataset).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::sample_dataset;
    use crate::dataset::{MIN_SAMPLES, Signal};

    /// A valid CSV with `rows` samples of 2 joints (t, q1, q2, tau1, tau2).
    fn csv_text(rows: usize) -> String {
        let mut s = String::from("t,q1,q2,tau1,tau2\n");
        for k in 0..rows {
            let t = k as f64 * 0.1;
            s.push_str(&format!("{t},{},{},{},{}\n", t * t, -t, 2.0 * t, 1.0));
        }
        s
    }

    /// Replaces field `field` (0-based) of line `line` (1-based) of `text`.
    fn with_field(text: &str, line: usize, field: usize, value: &str) -> String {
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let mut fields: Vec<&str> = lines[line - 1].split(',').collect();
        fields[field] = value;
        lines[line - 1] = fields.join(",");
        lines.join("\n") + "\n"
    }

    fn err(text: &str) -> DatasetError {
        parse_csv(text, None).unwrap_err()
    }

    #[test]
    fn parses_and_estimates_missing_derivatives() {
        let d = parse_csv(&csv_text(12), Some(2)).unwrap();
        assert_eq!((d.len(), d.joints()), (12, 2));
        assert_eq!(
            d.q(3),
            &[
                0.30000000000000004 * 0.30000000000000004,
                -0.30000000000000004
            ]
        );
        assert_eq!(
            d.qd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Q }
        );
        // q1 = t², exactly differentiated by the second-order scheme.
        for i in 0..d.len() {
            assert!((d.qd(i)[0] - 2.0 * d.t()[i]).abs() < 1e-9);
            assert!((d.qdd(i)[0] - 2.0).abs() < 1e-6);
        }
        let s = d.summary();
        assert!(
            s.derivatives.contains("qd, qdd estimated by"),
            "{}",
            s.derivatives
        );
        assert!(s.derivatives.contains("from q and t"));
    }

    #[test]
    fn columns_in_any_order_any_case_with_whitespace_and_crlf() {
        let mut s = String::from(" TAU2 , Q2,t ,tau1,qD1,qd2 ,q1\r\n");
        for k in 0..10 {
            let t = k as f64;
            s.push_str(&format!(
                "{},{},{t},{},{},{},{}\r\n",
                -t,
                2.0 * t,
                t + 1.0,
                0.5,
                0.25,
                3.0 * t
            ));
        }
        s.push_str("\r\n\n  \n");
        let d = parse_csv(&s, Some(2)).unwrap();
        assert_eq!(d.q(4), &[12.0, 8.0]);
        assert_eq!(d.qd(4), &[0.5, 0.25]);
        assert_eq!(d.tau(4), &[5.0, -4.0]);
        assert_eq!(d.qd_source(), DerivativeSource::Measured);
        assert_eq!(
            d.qdd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Qd }
        );
        assert_eq!(d.qdd(4), &[0.0, 0.0]);
        assert!(d.summary().derivatives.contains("qdd estimated by"));
    }

    #[test]
    fn quoted_fields_are_accepted() {
        let s = csv_text(10).replacen("t,q1", "\"t\",\"q1\"", 1);
        let s = s.replacen("0.1,", "\"0.1\",", 1);
        let d = parse_csv(&s, None).unwrap();
        assert_eq!(d.t()[1], 0.1);
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let mut x: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let m = 40;
        let n = 3;
        let mut t = vec![-1e-7];
        for _ in 1..m {
            let last = *t.last().unwrap();
            t.push(last + 1e-3 + (next() >> 11) as f64 / (1u64 << 53) as f64);
        }
        let mut col = |special: &[f64]| -> Vec<f64> {
            (0..m * n)
                .map(|k| {
                    if k < special.len() {
                        return special[k];
                    }
                    let v = f64::from_bits(next());
                    if v.is_finite() { v } else { 1.0 / 3.0 }
                })
                .collect()
        };
        let q = col(&[-0.0, 5e-324, f64::MAX, f64::MIN_POSITIVE, 0.1, 1e16, 1e-5]);
        let qd = col(&[]);
        let qdd = col(&[0.0]);
        let tau = col(&[-f64::MAX]);
        let d = Dataset::new(n, t, q, Some(qd), Some(qdd), tau).unwrap();
        let text = to_csv(&d);
        assert!(text.starts_with("t,q1,q2,q3,qd1,qd2,qd3,qdd1,qdd2,qdd3,tau1,tau2,tau3\n"));
        let back = parse_csv(&text, Some(3)).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(back.t()), bits(d.t()));
        assert_eq!(bits(back.q_flat()), bits(d.q_flat()));
        assert_eq!(bits(back.qd_flat()), bits(d.qd_flat()));
        assert_eq!(bits(back.qdd_flat()), bits(d.qdd_flat()));
        assert_eq!(bits(back.tau_flat()), bits(d.tau_flat()));
        assert_eq!(back.fingerprint(), d.fingerprint());
        assert_eq!(to_csv(&back), text);
        let mut buf = Vec::new();
        write_csv(&d, &mut buf).unwrap();
        assert_eq!(buf, text.as_bytes());
        // And the small fixture.
        let s = sample_dataset();
        assert_eq!(parse_csv(&to_csv(&s), None).unwrap(), s);
    }

    // ---- bad inputs: each asserts the variant and that the message names line/column ----

    #[test]
    fn empty_input() {
        for text in ["", "\n\n", "  \r\n \n", "\u{feff}"] {
            assert!(
                matches!(err(text), DatasetError::EmptyInput { .. }),
                "{text:?}"
            );
        }
        let e = err("t,q1,tau1\n");
        assert!(
            matches!(
                e,
                DatasetError::TooFewSamples {
                    found: 0,
                    min: MIN_SAMPLES
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn unknown_columns_are_all_named() {
        let text = csv_text(10).replacen("t,q1,q2,tau1,tau2", "t,q1,q2,tau1,tau2,foo,q0", 1);
        let e = err(&text);
        match &e {
            DatasetError::UnknownColumns {
                line: 1, columns, ..
            } => {
                assert_eq!(columns.len(), 2);
                assert_eq!(
                    columns[0],
                    Column {
                        number: 6,
                        name: "foo".into()
                    }
                );
                assert_eq!(columns[1].number, 7);
            }
            other => panic!("{other:?}"),
        }
        let msg = e.to_string();
        assert!(
            msg.contains("line 1")
                && msg.contains("column 6 (\"foo\")")
                && msg.contains("column 7 (\"q0\")"),
            "{msg}"
        );
        // Leading zeros and empty names are unknown too.
        assert!(matches!(
            err("t,q01,tau1\n"),
            DatasetError::UnknownColumns { .. }
        ));
        assert!(matches!(
            err("t,q1,tau1,\n"),
            DatasetError::UnknownColumns { .. }
        ));
    }

    /// An unfriendly header costs little and answers briefly: at most a few columns are named,
    /// names are cut, and a header too wide for any robot is refused before its columns are.
    #[test]
    fn error_messages_do_not_repeat_the_input_without_bound() {
        let long = "x".repeat(10_000);
        let header = format!("t,q1,tau1,{long},{}\n", vec!["bad"; 20].join(","));
        let e = err(&header);
        let DatasetError::UnknownColumns { columns, total, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!(*total, 21);
        assert_eq!(columns.len(), MAX_NAMED_COLUMNS);
        assert_eq!(columns[0].name.len(), MAX_COLUMN_NAME);
        let msg = e.to_string();
        assert!(
            msg.contains("and 13 more") && msg.len() < 1000,
            "{}",
            msg.len()
        );
        // Millions of empty names: refused by their count.
        let wide = format!("t{}\n", ",".repeat(2_000_000));
        let e = err(&wide);
        assert!(
            matches!(
                e,
                DatasetError::TooManyColumns {
                    found: 2_000_001,
                    max: MAX_COLUMNS,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(e.to_string().len() < 200);
    }

    #[test]
    fn duplicate_column() {
        let e = err("t,q1,tau1,Q1\n");
        assert!(
            matches!(
                e,
                DatasetError::DuplicateColumn {
                    line: 1,
                    first: 2,
                    second: 4,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .contains("line 1: duplicate column \"Q1\" (columns 2 and 4)"),
            "{e}"
        );
    }

    #[test]
    fn missing_tau_and_q_columns() {
        let e = err("t,q1,q2\n0,1,2\n");
        match &e {
            DatasetError::MissingColumns { line: 1, missing } => {
                assert_eq!(missing, &["tau1..tauN"])
            }
            other => panic!("{other:?}"),
        }
        assert!(
            e.to_string()
                .contains("line 1: missing column(s): tau1..tauN"),
            "{e}"
        );
        let e = err("qd1,tau1\n");
        match &e {
            DatasetError::MissingColumns { missing, .. } => assert_eq!(missing, &["t", "q1..qN"]),
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().contains("line 1"), "{e}");
    }

    #[test]
    fn joint_columns_must_be_contiguous() {
        let e = err("t,q1,q3,tau1,tau2,tau3\n");
        assert!(
            matches!(
                e,
                DatasetError::JointGap {
                    line: 1,
                    quantity: "q",
                    missing: 2,
                    highest: 3
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string().contains("q2 is missing while q3 is present"),
            "{e}"
        );
        let e = err("t,q2,tau2\n");
        assert!(
            matches!(
                e,
                DatasetError::JointGap {
                    missing: 1,
                    highest: 2,
                    ..
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn inconsistent_joint_counts() {
        let e = err("t,q1,q2,tau1\n");
        assert!(
            matches!(
                e,
                DatasetError::InconsistentJoints {
                    quantity: "tau",
                    found: 1,
                    expected: 2,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .starts_with("line 1: tau has 1 joint value(s), but q has 2"),
            "{e}"
        );
        let e = err("t,q1,q2,qd1,tau1,tau2\n");
        assert!(
            matches!(
                e,
                DatasetError::InconsistentJoints {
                    quantity: "qd",
                    found: 1,
                    ..
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn joint_count_differs_from_the_robot() {
        let e = parse_csv(&csv_text(10), Some(6)).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::JointCountMismatch {
                    found: 2,
                    expected: 6,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .contains("line 1: the data has 2 joint(s), but the robot has 6"),
            "{e}"
        );
    }

    #[test]
    fn ragged_row() {
        let text = with_field(&csv_text(12), 5, 4, "1,2");
        let e = err(&text);
        assert!(
            matches!(
                e,
                DatasetError::RaggedRow {
                    line: 5,
                    fields: 6,
                    expected: 5,
                    header_line: 1
                }
            ),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            "line 5 has 6 field(s), but the header (line 1) has 5"
        );
        let base = csv_text(12);
        let mut short: Vec<&str> = base.lines().collect();
        short[7] = "0.7,1";
        let e = err(&short.join("\n"));
        assert!(
            matches!(
                e,
                DatasetError::RaggedRow {
                    line: 8,
                    fields: 2,
                    ..
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn non_finite_values_in_every_spelling() {
        for value in [
            "NaN",
            "nan",
            "inf",
            "-inf",
            "+inf",
            "infinity",
            "-Infinity",
            "INF",
            "1e999",
            "-1e400",
        ] {
            let e = err(&with_field(&csv_text(12), 4, 2, value));
            match &e {
                DatasetError::NonFinite {
                    at:
                        Location::Csv {
                            line: 4,
                            column: Some(c),
                        },
                    value: v,
                } => {
                    assert_eq!((c.number, c.name.as_str(), v.as_str()), (3, "q2", value));
                }
                other => panic!("{value}: {other:?}"),
            }
            assert!(
                e.to_string()
                    .starts_with("line 4, column 3 (\"q2\"): non-finite value"),
                "{e}"
            );
        }
    }

    #[test]
    fn unparsable_numbers() {
        for value in ["abc", "1.2.3", "0x10", "1,5e", "--1", "1 2"] {
            let text = with_field(&csv_text(12), 6, 3, value);
            let e = err(&text);
            if value.contains(',') {
                assert!(
                    matches!(e, DatasetError::RaggedRow { line: 6, .. }),
                    "{e:?}"
                );
                continue;
            }
            assert!(
                matches!(e, DatasetError::InvalidNumber { .. }),
                "{value}: {e:?}"
            );
            let msg = e.to_string();
            assert!(
                msg.starts_with(&format!(
                    "line 6, column 4 (\"tau1\"): cannot parse {value:?}"
                )),
                "{msg}"
            );
        }
    }

    #[test]
    fn empty_value() {
        let e = err(&with_field(&csv_text(12), 3, 1, "  "));
        assert!(
            matches!(
                &e,
                DatasetError::EmptyValue {
                    at: Location::Csv {
                        line: 3,
                        column: Some(_)
                    }
                }
            ),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            "line 3, column 2 (\"q1\"): empty value, a number is required"
        );
    }

    #[test]
    fn non_increasing_time() {
        let e = err(&with_field(&csv_text(12), 7, 0, "0.4"));
        assert!(
            matches!(
                e,
                DatasetError::NonIncreasingTime {
                    t: 0.4,
                    previous: 0.4,
                    ..
                }
            ),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            "line 7, column 1 (\"t\"): t = 0.4 is not greater than previous t = 0.4"
        );
        let e = err(&with_field(&csv_text(12), 9, 0, "0.1"));
        assert!(
            e.to_string().starts_with(
                "line 9, column 1 (\"t\"): t = 0.1 is not greater than previous t = 0.6"
            ),
            "{e}"
        );
    }

    #[test]
    fn too_few_samples() {
        let e = err(&csv_text(MIN_SAMPLES - 1));
        assert!(
            matches!(e, DatasetError::TooFewSamples { found: 9, min: 10 }),
            "{e:?}"
        );
        assert!(e.to_string().contains("9"), "{e}");
    }

    #[test]
    fn blank_line_in_the_middle() {
        let text = csv_text(12).replacen("\n0.3", "\n\n0.3", 1);
        let e = err(&text);
        assert!(matches!(e, DatasetError::BlankLine { line: 5 }), "{e:?}");
        assert!(e.to_string().starts_with("line 5 is blank"), "{e}");
        let e = err(&format!("\n{}", csv_text(12)));
        assert!(matches!(e, DatasetError::BlankLine { line: 1 }), "{e:?}");
        // CR LF endings count one line each.
        let e = err(&csv_text(12)
            .replace('\n', "\r\n")
            .replacen("\r\n0.3", "\r\n \r\n0.3", 1));
        assert!(matches!(e, DatasetError::BlankLine { line: 5 }), "{e:?}");
    }

    #[test]
    fn line_numbers_are_exact_with_crlf() {
        let text = with_field(&csv_text(12), 11, 2, "x").replace('\n', "\r\n");
        let e = err(&text);
        assert!(e.to_string().starts_with("line 11, column 3"), "{e}");
    }

    #[test]
    fn stray_carriage_return() {
        let text = with_field(&csv_text(12), 4, 2, "1\r2");
        let e = err(&text);
        assert!(
            matches!(e, DatasetError::CsvSyntax { line: 4, .. }),
            "{e:?}"
        );
        assert!(e.to_string().starts_with("line 4: "), "{e}");
    }
}
