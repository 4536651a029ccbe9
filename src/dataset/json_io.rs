//! The JSON format (see the [module documentation](super)).
//!
//! Numbers are read with serde_json's `float_roundtrip` feature (enabled in `Cargo.toml`):
//! without it serde_json can read a shortest-representation number one unit in the last place
//! off, which would break the bit-exact round trip.

use std::io;

use serde::Deserialize;

use super::{Dataset, DatasetError, DerivativeSource, Location, Parts, fmt_f64};
use crate::field::display_bounded;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Document {
    samples: Vec<JsonSample>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonSample {
    t: Num,
    q: Vec<Num>,
    #[serde(default)]
    qd: Option<Vec<Num>>,
    #[serde(default)]
    qdd: Option<Vec<Num>>,
    tau: Vec<Num>,
}

/// A JSON number. The crate enables serde_json's `float_roundtrip` feature, so decimal text
/// converts to the correctly rounded `f64` and the bit-exact round trip holds.
#[derive(Deserialize)]
#[serde(transparent)]
struct Num(f64);

/// The longest message a JSON error keeps, bytes: serde's messages quote the input (an unknown
/// member's name), which can be as long as the upload.
const MAX_MESSAGE_BYTES: usize = 2048;

fn json_error(e: serde_json::Error) -> DatasetError {
    // serde_json appends " at line L column C"; the position is kept in fields instead.
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let text = display_bounded(&e, MAX_MESSAGE_BYTES + suffix.len());
    let message = match text.strip_suffix(&suffix) {
        Some(message) => message.to_owned(),
        None => text,
    };
    DatasetError::Json {
        line: e.line(),
        column: e.column(),
        message,
    }
}

fn push_joints(
    out: &mut Vec<f64>,
    values: &[Num],
    joints: usize,
    sample: usize,
    field: &'static str,
) -> Result<(), DatasetError> {
    if values.len() != joints {
        return Err(DatasetError::InconsistentJoints {
            at: Location::Json {
                sample,
                field,
                index: None,
            },
            quantity: field,
            found: values.len(),
            expected: joints,
        });
    }
    out.extend(values.iter().map(|v| v.0));
    Ok(())
}

/// Parses the JSON format (see the [module documentation](super)). With `expected_joints`, a
/// different joint count is an error.
pub fn parse_json(text: &str, expected_joints: Option<usize>) -> Result<Dataset, DatasetError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(DatasetError::EmptyInput {
            what: "expected a JSON object with a \"samples\" array",
        });
    }
    let document: Document = serde_json::from_str(text).map_err(json_error)?;
    let samples = document.samples;
    let Some(first) = samples.first() else {
        return Err(DatasetError::TooFewSamples {
            found: 0,
            min: super::MIN_SAMPLES,
        });
    };
    let n = first.q.len();
    let first_q = Location::Json {
        sample: 0,
        field: "q",
        index: None,
    };
    if n == 0 {
        return Err(DatasetError::NoJoints { at: first_q });
    }
    if let Some(expected) = expected_joints
        && expected != n
    {
        return Err(DatasetError::JointCountMismatch {
            at: first_q,
            found: n,
            expected,
        });
    }
    let (has_qd, has_qdd) = (first.qd.is_some(), first.qdd.is_some());
    let m = samples.len();
    let mut t = Vec::with_capacity(m);
    let (mut q, mut tau) = (Vec::with_capacity(m * n), Vec::with_capacity(m * n));
    let mut qd = Vec::with_capacity(if has_qd { m * n } else { 0 });
    let mut qdd = Vec::with_capacity(if has_qdd { m * n } else { 0 });
    for (k, s) in samples.iter().enumerate() {
        if let Some(&previous) = t.last()
            && s.t.0 <= previous
        {
            return Err(DatasetError::NonIncreasingTime {
                at: Location::Json {
                    sample: k,
                    field: "t",
                    index: None,
                },
                t: s.t.0,
                previous,
            });
        }
        t.push(s.t.0);
        push_joints(&mut q, &s.q, n, k, "q")?;
        for (field, present, values, out) in [
            ("qd", has_qd, &s.qd, &mut qd),
            ("qdd", has_qdd, &s.qdd, &mut qdd),
        ] {
            match values {
                Some(values) if present => push_joints(out, values, n, k, field)?,
                None if !present => {}
                _ => {
                    return Err(DatasetError::MixedOptional {
                        sample: k,
                        field,
                        present: !present,
                    });
                }
            }
        }
        push_joints(&mut tau, &s.tau, n, k, "tau")?;
    }
    Dataset::build(
        Parts {
            joints: n,
            t,
            q,
            qd: has_qd.then_some(qd),
            qdd: has_qdd.then_some(qdd),
            tau,
        },
        DerivativeSource::Measured,
    )
}

fn push_array(out: &mut String, name: &str, values: &[f64]) {
    out.push_str(", \"");
    out.push_str(name);
    out.push_str("\": [");
    for (j, &v) in values.iter().enumerate() {
        if j > 0 {
            out.push_str(", ");
        }
        fmt_f64(out, v);
    }
    out.push(']');
}

/// Writes `dataset` in the JSON format, one sample per line, shortest round-trip numbers.
pub fn to_json(dataset: &Dataset) -> String {
    let n = dataset.joints();
    let mut out = String::with_capacity(dataset.len() * (4 * n + 1) * 22 + 64);
    out.push_str("{\"samples\": [\n");
    for (k, s) in dataset.samples().enumerate() {
        out.push_str("  {\"t\": ");
        fmt_f64(&mut out, s.t);
        push_array(&mut out, "q", s.q);
        push_array(&mut out, "qd", s.qd);
        push_array(&mut out, "qdd", s.qdd);
        push_array(&mut out, "tau", s.tau);
        out.push('}');
        if k + 1 < dataset.len() {
            out.push(',');
        }
        out.push('\n');
    }
    out.push_str("]}\n");
    out
}

/// Writes [`to_json`]'s text to `writer`.
pub fn write_json<W: io::Write>(dataset: &Dataset, mut writer: W) -> io::Result<()> {
    writer.write_all(to_json(dataset).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::sample_dataset;
    use crate::dataset::{MIN_SAMPLES, Signal};

    fn json_text(rows: usize, with_qd: bool) -> String {
        let samples: Vec<String> = (0..rows)
            .map(|k| {
                let t = k as f64 * 0.1;
                let qd = if with_qd {
                    format!(", \"qd\": [{}, -1]", 2.0 * t)
                } else {
                    String::new()
                };
                format!(
                    "  {{\"t\": {t}, \"q\": [{}, {}]{qd}, \"tau\": [1, 2]}}",
                    t * t,
                    -t
                )
            })
            .collect();
        format!("{{\"samples\": [\n{}\n]}}\n", samples.join(",\n"))
    }

    fn err(text: &str) -> DatasetError {
        parse_json(text, None).unwrap_err()
    }

    #[test]
    fn parses_and_estimates() {
        let d = parse_json(&json_text(12, false), Some(2)).unwrap();
        assert_eq!((d.len(), d.joints()), (12, 2));
        assert_eq!(
            d.qd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Q }
        );
        assert!((d.qd(5)[0] - 1.0).abs() < 1e-9);
        let d = parse_json(&json_text(12, true), Some(2)).unwrap();
        assert_eq!(d.qd_source(), DerivativeSource::Measured);
        assert_eq!(
            d.qdd_source(),
            DerivativeSource::FiniteDifference { from: Signal::Qd }
        );
        assert_eq!(d.qd(5), &[1.0, -1.0]);
        // null is the same as absent.
        let nulls = json_text(12, false).replace("\"tau\"", "\"qdd\": null, \"tau\"");
        assert!(parse_json(&nulls, None).is_ok());
    }

    #[test]
    fn numbers_parse_exactly() {
        // serde_json without float_roundtrip misreads this shortest representation.
        let text = "2.0615173473526642";
        let exact: f64 = text.parse().unwrap();
        let Num(ours) = serde_json::from_str::<Num>(text).unwrap();
        assert_eq!(ours.to_bits(), exact.to_bits());
        // Negative zero survives.
        let Num(z) = serde_json::from_str::<Num>("-0").unwrap();
        assert!(z == 0.0 && z.is_sign_negative());
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let mut x: u64 = 0x1234_5678_9abc_def1;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let (m, n) = (30, 4);
        let t: Vec<f64> = (0..m).map(|k| k as f64 * 0.25 + 1e-9).collect();
        let mut col = |special: &[f64]| -> Vec<f64> {
            (0..m * n)
                .map(|k| {
                    if k < special.len() {
                        return special[k];
                    }
                    match next() % 3 {
                        0 => {
                            let v = f64::from_bits(next());
                            if v.is_finite() { v } else { 0.5 }
                        }
                        _ => (next() >> 11) as f64 / (1u64 << 53) as f64 * 20.0 - 10.0,
                    }
                })
                .collect()
        };
        let q = col(&[
            -0.0,
            5e-324,
            f64::MAX,
            2.0615173473526642,
            -2.5735963103434774,
        ]);
        let qd = col(&[]);
        let qdd = col(&[]);
        let tau = col(&[1e300, -1e-300]);
        let d = Dataset::new(n, t, q, Some(qd), Some(qdd), tau).unwrap();
        let text = to_json(&d);
        let back = parse_json(&text, Some(n)).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(back.t()), bits(d.t()));
        assert_eq!(bits(back.q_flat()), bits(d.q_flat()));
        assert_eq!(bits(back.qd_flat()), bits(d.qd_flat()));
        assert_eq!(bits(back.qdd_flat()), bits(d.qdd_flat()));
        assert_eq!(bits(back.tau_flat()), bits(d.tau_flat()));
        assert_eq!(back.fingerprint(), d.fingerprint());
        assert_eq!(to_json(&back), text);
        // The output is ordinary JSON.
        let value: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(value["samples"].as_array().unwrap().len(), m);
        let mut buf = Vec::new();
        write_json(&d, &mut buf).unwrap();
        assert_eq!(buf, text.as_bytes());
        let s = sample_dataset();
        assert_eq!(parse_json(&to_json(&s), None).unwrap(), s);
        // CSV and JSON agree.
        assert_eq!(
            crate::dataset::parse_csv(&crate::dataset::to_csv(&d), None).unwrap(),
            back
        );
    }

    #[test]
    fn empty_input() {
        assert!(matches!(err(""), DatasetError::EmptyInput { .. }));
        assert!(matches!(err(" \n"), DatasetError::EmptyInput { .. }));
        assert!(matches!(
            err(r#"{"samples": []}"#),
            DatasetError::TooFewSamples { found: 0, .. }
        ));
    }

    #[test]
    fn an_unknown_member_with_a_huge_name_gives_a_bounded_message() {
        let key = "k".repeat(1 << 20);
        let e = err(&format!(r#"{{"samples": [], "{key}": 1}}"#));
        let DatasetError::Json { line, message, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!(*line, 1);
        assert!(message.len() <= MAX_MESSAGE_BYTES + 64, "{}", message.len());
        assert!(message.starts_with("unknown field `kkk"), "{message}");
        assert!(message.ends_with("more bytes)"), "{message}");
    }

    #[test]
    fn unknown_fields_are_rejected_with_position() {
        let text =
            json_text(12, false).replacen("\"tau\": [1, 2]}", "\"tau\": [1, 2], \"torque\": 3}", 2);
        let e = err(&text);
        assert!(matches!(e, DatasetError::Json { line: 2, .. }), "{e:?}");
        assert!(e.to_string().starts_with("JSON line 2, column"), "{e}");
        assert!(e.to_string().contains("unknown field `torque`"), "{e}");
        let e = err(r#"{"samples": [], "robot": "x"}"#);
        assert!(e.to_string().contains("unknown field `robot`"), "{e}");
    }

    #[test]
    fn non_finite_and_syntax_errors() {
        for bad in ["NaN", "Infinity", "-inf", "1e999"] {
            let text = json_text(12, false).replacen(
                "\"t\": 0.30000000000000004",
                &format!("\"t\": {bad}"),
                1,
            );
            let e = err(&text);
            assert!(
                matches!(e, DatasetError::Json { line: 5, .. }),
                "{bad}: {e:?}"
            );
        }
        let e = err("{\"samples\": [\n{\"t\": 0, \"q\": [1,], \"tau\": [1]}]}");
        assert!(matches!(e, DatasetError::Json { line: 2, .. }), "{e:?}");
    }

    #[test]
    fn missing_field() {
        let text = json_text(12, false).replacen(", \"tau\": [1, 2]", "", 1);
        let e = err(&text);
        assert!(e.to_string().contains("missing field `tau`"), "{e}");
        assert!(matches!(e, DatasetError::Json { line: 2, .. }), "{e:?}");
    }

    #[test]
    fn ragged_joint_vectors() {
        let text = json_text(12, false).replacen("\"tau\": [1, 2]", "\"tau\": [1]", 4);
        let e = err(&text);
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
        assert!(e.to_string().starts_with("samples[0].tau:"), "{e}");
        let text =
            json_text(12, false).replacen("\"q\": [0.25, -0.5]", "\"q\": [0.25, -0.5, 1]", 1);
        let e = err(&text);
        assert!(e.to_string().starts_with("samples[5].q: q has 3"), "{e}");
        assert!(matches!(
            err(r#"{"samples": [{"t": 0, "q": [], "tau": []}]}"#),
            DatasetError::NoJoints { .. }
        ));
    }

    #[test]
    fn optional_fields_all_or_none() {
        let text = json_text(12, true).replacen(", \"qd\": [0.6000000000000001, -1]", "", 1);
        let e = err(&text);
        assert!(
            matches!(
                e,
                DatasetError::MixedOptional {
                    sample: 3,
                    field: "qd",
                    present: false
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .starts_with("samples[3].qd is missing, but it is present in samples[0]"),
            "{e}"
        );
        let text = json_text(12, false).replacen(
            "\"tau\": [1, 2]}\n",
            "\"qdd\": [1, 1], \"tau\": [1, 2]}\n",
            1,
        );
        let e = err(&text);
        assert!(
            matches!(
                e,
                DatasetError::MixedOptional {
                    field: "qdd",
                    present: true,
                    ..
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn non_increasing_time_and_joint_mismatch() {
        let text = json_text(12, false).replacen("\"t\": 0.5", "\"t\": 0.1", 1);
        let e = err(&text);
        assert!(
            matches!(e, DatasetError::NonIncreasingTime { t: 0.1, .. }),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .starts_with("samples[5].t: t = 0.1 is not greater than previous t = 0.4"),
            "{e}"
        );
        let e = parse_json(&json_text(12, false), Some(7)).unwrap_err();
        assert!(
            matches!(
                e,
                DatasetError::JointCountMismatch {
                    found: 2,
                    expected: 7,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(e.to_string().starts_with("samples[0].q:"), "{e}");
        let e = err(&json_text(5, false));
        assert!(
            matches!(
                e,
                DatasetError::TooFewSamples {
                    found: 5,
                    min: MIN_SAMPLES
                }
            ),
            "{e:?}"
        );
    }
}
