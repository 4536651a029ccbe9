//! Generic line figures: panels of labelled series on linear axes.

use plotters::prelude::*;

use super::{COLOURS, PlotError, drawing};

/// One curve.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// One panel: a title, axis labels (with units) and curves.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-9 * hi.abs().max(1.0));
    (lo - pad, hi + pad)
}

/// Panels laid out `columns` wide as one SVG document with an overall caption.
pub fn panels_svg(caption: &str, panels: &[Panel], columns: usize) -> Result<String, PlotError> {
    if panels.is_empty() {
        return Err(PlotError::Drawing(
            "a figure needs at least one panel".into(),
        ));
    }
    let columns = columns.clamp(1, panels.len());
    let rows = panels.len().div_ceil(columns);
    let (w, h) = (520u32, 380u32);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w * columns as u32, h * rows as u32 + 40))
            .into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let root = root.titled(caption, ("sans-serif", 22)).map_err(drawing)?;
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let (x0, x1) = range(
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|p| p.0)),
            );
            let (y0, y1) = range(
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|p| p.1)),
            );
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(drawing)?;
            chart
                .configure_mesh()
                .x_desc(panel.x_label.as_str())
                .y_desc(panel.y_label.as_str())
                .draw()
                .map_err(drawing)?;
            for (i, s) in panel.series.iter().enumerate() {
                let colour = COLOURS[i % COLOURS.len()];
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied(),
                        colour.stroke_width(2),
                    ))
                    .map_err(drawing)?
                    .label(s.label.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(drawing)?;
        }
        root.present().map_err(drawing)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_titles_labels_and_legends() {
        let panel = Panel {
            title: "Joint 5 position".into(),
            x_label: "t (s)".into(),
            y_label: "q5 (rad)".into(),
            series: vec![
                Series {
                    label: "IWOA-RBF".into(),
                    points: (0..50)
                        .map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin()))
                        .collect(),
                },
                Series {
                    label: "cubic".into(),
                    points: vec![(0.0, 0.0), (5.0, 1.0)],
                },
            ],
        };
        let svg = panels_svg("Figure 5", &[panel.clone(), panel], 2).unwrap();
        for text in [
            "Figure 5",
            "Joint 5 position",
            "t (s)",
            "q5 (rad)",
            "IWOA-RBF",
            "cubic",
        ] {
            assert!(svg.contains(text), "missing {text}");
        }
        assert!(panels_svg("empty", &[], 1).is_err());
    }
}
