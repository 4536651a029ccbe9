//! SVG figures with plotters (SVG backend only, no font files: text is written as SVG `<text>`
//! elements and rendered by the viewer).
//!
//! [`plan_svg`] draws a planned motion: joint positions, velocities and accelerations over
//! time (see [`plan`]).
//!
//! [`convergence_svg`] draws the paper's Figure 2: for each benchmark function a panel with the
//! mean best value per iteration of every algorithm, on a logarithmic y axis. The log axis is
//! drawn as `log10(value)` on a linear axis labelled in powers of ten, because plotters' own
//! log axis drops every tick below about 2.2e-16 and optimiser curves reach 1e-80.

pub mod plan;
mod series;

pub use series::{Panel, Series, panels_svg};

use plotters::prelude::*;
use thiserror::Error;

use crate::optim::{BenchEntry, BenchReport};
pub use plan::{cycle_svg, plan_svg, trajectory_svg};

/// Smallest value drawn on a logarithmic axis: values `<= 0` (an exact optimum) and smaller
/// positive values are drawn at this floor.
pub const LOG_FLOOR: f64 = 1e-300;

/// Why a figure could not be drawn.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlotError {
    /// The report has nothing to draw.
    #[error("the benchmark report has no entries")]
    EmptyReport,
    /// plotters failed.
    #[error("drawing failed: {0}")]
    Drawing(String),
    /// The plan's polynomials do not form a trajectory.
    #[error("the trajectory cannot be drawn: {0}")]
    InvalidTrajectory(String),
}

pub(crate) fn drawing<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Drawing(e.to_string())
}

/// Width and height of one panel in pixels.
const PANEL: (u32, u32) = (640, 480);

/// Colours of the series, in entry order within a panel.
const COLOURS: [RGBColor; 6] = [BLUE, RED, MAGENTA, GREEN, BLACK, CYAN];

/// `log10` of a value clamped below at [`LOG_FLOOR`] (NaN is drawn at the floor, `+inf` at the
/// largest finite value).
fn log10_floored(v: f64) -> f64 {
    if v.is_nan() || v < LOG_FLOOR {
        LOG_FLOOR.log10()
    } else {
        v.min(f64::MAX).log10()
    }
}

/// Tick label of the exponent `e`: `1e-20` at integers, `3.2e-5` in between.
fn power_of_ten(e: f64) -> String {
    if (e - e.round()).abs() < 1e-9 {
        format!("1e{}", e.round() as i64)
    } else {
        format!("{:.1e}", 10f64.powf(e))
    }
}

/// The convergence curves of a benchmark report as an SVG document: one panel per function
/// (two per row), log-scale y (mean best value; values below [`LOG_FLOOR`], including exact
/// zeros, are drawn at the floor), x the
/// iteration (0 = initial population), one line per algorithm with a legend.
pub fn convergence_svg(report: &BenchReport) -> Result<String, PlotError> {
    let mut functions = Vec::new();
    for e in &report.entries {
        if !functions.contains(&e.function) {
            functions.push(e.function);
        }
    }
    if functions.is_empty() {
        return Err(PlotError::EmptyReport);
    }
    let cols = functions.len().min(2);
    let rows = functions.len().div_ceil(cols);
    let size = (PANEL.0 * cols as u32, PANEL.1 * rows as u32);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let panels = root.split_evenly((rows, cols));
        for (panel, &function) in panels.iter().zip(&functions) {
            let entries: Vec<&BenchEntry> = report
                .entries
                .iter()
                .filter(|e| e.function == function)
                .collect();
            let title = format!(
                "{} (dim {}, {} runs)",
                function.title(),
                report.config.dim,
                report.config.runs
            );
            draw_panel(panel, &title, &entries)?;
        }
        root.present().map_err(drawing)?;
    }
    Ok(svg)
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    entries: &[&BenchEntry],
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let last = entries.iter().map(|e| e.curve.len()).max().unwrap_or(1);
    let x_max = (last.saturating_sub(1)).max(1) as f64;
    // Exponents: values are drawn as log10 on a linear axis labelled in powers of ten.
    let exps = entries
        .iter()
        .flat_map(|e| e.curve.iter().map(|&v| log10_floored(v)));
    let (lo, hi) = exps.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() {
        (lo.floor(), hi.ceil())
    } else {
        (LOG_FLOOR.log10(), 0.0)
    };
    if hi - lo < 1.0 {
        lo -= 1.0;
        hi += 1.0;
    }

    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..x_max, lo..hi)
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .x_desc("iteration")
        .y_desc("mean best value (log scale)")
        .y_labels(10)
        .y_label_formatter(&|v| power_of_ten(*v))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .draw()
        .map_err(drawing)?;
    for (k, e) in entries.iter().enumerate() {
        let colour = COLOURS[k % COLOURS.len()];
        chart
            .draw_series(LineSeries::new(
                e.curve
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| (i as f64, log10_floored(v).min(hi))),
                colour.stroke_width(2),
            ))
            .map_err(drawing)?
            .label(e.algorithm.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(drawing)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{BenchConfig, TestFunction, run_benchmark};

    #[test]
    fn svg_has_titles_and_legend() {
        let config = BenchConfig {
            functions: vec![TestFunction::Sphere, TestFunction::Griewank],
            dim: 3,
            population: 6,
            iterations: 8,
            runs: 2,
            seed: 1,
        };
        let report = run_benchmark(&config).unwrap();
        let svg = convergence_svg(&report).unwrap();
        if std::env::var_os("JOULEPLAN_DUMP_SVG").is_some() {
            println!("{svg}");
        }
        assert!(svg.starts_with("<svg"), "{}", &svg[..svg.len().min(80)]);
        assert!(svg.trim_end().ends_with("</svg>"));
        for needle in [
            "Sphere (dim 3, 2 runs)",
            "Griewank (dim 3, 2 runs)",
            "iteration",
            "mean best value (log scale)",
            // plotters writes each text on its own line: `<text ...>\nTEXT\n</text>`.
            "\nWOA\n</text>",
            "\nIWOA\n</text>",
            "\nIWOA-norm\n</text>",
            "\nCS\n</text>",
        ] {
            assert!(svg.contains(needle), "missing {needle}");
        }
        assert!(svg.matches("<polyline").count() >= 8);
    }

    #[test]
    fn empty_report_and_zero_values() {
        let mut report = run_benchmark(&BenchConfig {
            functions: vec![TestFunction::Sphere],
            dim: 2,
            population: 4,
            iterations: 3,
            runs: 1,
            seed: 0,
        })
        .unwrap();
        for e in &mut report.entries {
            e.curve.iter_mut().for_each(|v| *v = 0.0);
        }
        assert!(convergence_svg(&report).is_ok());
        report.entries.clear();
        assert_eq!(convergence_svg(&report), Err(PlotError::EmptyReport));
    }
}
