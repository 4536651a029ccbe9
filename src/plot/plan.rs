//! The figure of a planned motion: joint positions, velocities and accelerations over time,
//! one panel each, one line per joint with a legend, drawn from the plan's polynomials (exact,
//! not from its optional samples). A work cycle's figure spans the whole cycle, dwells
//! included, with a dashed line at every waypoint.

use plotters::prelude::*;

use super::{PlotError, drawing};
use crate::planner::Plan;
use crate::planner::cycle::Cycle;
use crate::trajectory::Trajectory;

/// Size of the whole figure, pixels.
const SIZE: (u32, u32) = (900, 1200);
/// Points per curve.
const POINTS: usize = 400;
/// Line colours, in joint order (repeating after ten joints).
const JOINT_COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The figure of `plan`: `joint_names` label the lines (`joint N` where a name is missing).
pub fn plan_svg(plan: &Plan, joint_names: &[String]) -> Result<String, PlotError> {
    let trajectory = plan
        .trajectory()
        .map_err(|e| PlotError::InvalidTrajectory(e.to_string()))?;
    let caption = format!(
        "Energy-optimal plan: {:.3} s, {:.3} J ({} energy model)",
        plan.duration_s,
        plan.energy_j,
        plan.energy_model.name()
    );
    trajectory_svg(&trajectory, joint_names, &caption)
}

/// The figure of any trajectory, with `caption` above the three panels.
pub fn trajectory_svg(
    trajectory: &Trajectory,
    joint_names: &[String],
    caption: &str,
) -> Result<String, PlotError> {
    let motion = Motion {
        dof: trajectory.dof(),
        duration: trajectory.duration,
        marks: Vec::new(),
    };
    motion_svg(&motion, joint_names, caption, &|t, q, qd, qdd| {
        trajectory
            .eval(t, q, qd, qdd)
            .map_err(|e| PlotError::InvalidTrajectory(e.to_string()))
    })
}

/// The figure of a work cycle over its whole takt, with a dashed line at each waypoint (where
/// a segment starts or ends; dwells are flat stretches between two lines).
pub fn cycle_svg(cycle: &Cycle, joint_names: &[String]) -> Result<String, PlotError> {
    let trajectories = cycle
        .trajectories()
        .map_err(|e| PlotError::InvalidTrajectory(e.to_string()))?;
    let dof = trajectories.first().map_or(0, Trajectory::dof);
    let mut marks = Vec::with_capacity(2 * cycle.segments.len());
    for s in &cycle.segments {
        marks.push(s.start_s);
        marks.push(s.start_s + s.duration_s);
    }
    marks.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let flying = cycle.waypoints.iter().filter(|w| !w.stop).count();
    let caption = format!(
        "Work cycle: {} segments, {flying} fly-by points, {:.3} s, {:.3} J ({} energy model)",
        cycle.segments.len(),
        cycle.cycle_time_s,
        cycle.energy_j,
        cycle.energy_model.name()
    );
    let motion = Motion {
        dof,
        duration: cycle.cycle_time_s,
        marks,
    };
    motion_svg(&motion, joint_names, &caption, &|t, q, qd, qdd| {
        cycle
            .state_at(&trajectories, t, q, qd, qdd)
            .map(|_| ())
            .map_err(|e| PlotError::InvalidTrajectory(e.to_string()))
    })
}

/// What a figure spans: joints, time, and the times marked by a dashed vertical line.
struct Motion {
    dof: usize,
    duration: f64,
    marks: Vec<f64>,
}

/// The state at a time, into `q`, `qd` and `qdd`.
type StateAt<'a> = dyn Fn(f64, &mut [f64], &mut [f64], &mut [f64]) -> Result<(), PlotError> + 'a;

fn motion_svg(
    motion: &Motion,
    joint_names: &[String],
    caption: &str,
    state_at: &StateAt<'_>,
) -> Result<String, PlotError> {
    let (n, tf) = (motion.dof, motion.duration);
    if n == 0 || !(tf.is_finite() && tf > 0.0) {
        return Err(PlotError::InvalidTrajectory(format!(
            "{n} joints over {tf} s: nothing to draw"
        )));
    }
    // curves[quantity][joint] = points (t, value).
    let mut curves = vec![vec![Vec::with_capacity(POINTS + 1); n]; 3];
    let (mut q, mut qd, mut qdd) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for s in 0..=POINTS {
        let t = tf * s as f64 / POINTS as f64;
        state_at(t, &mut q, &mut qd, &mut qdd)?;
        for j in 0..n {
            curves[0][j].push((t, q[j]));
            curves[1][j].push((t, qd[j]));
            curves[2][j].push((t, qdd[j]));
        }
    }
    let names: Vec<String> = (0..n)
        .map(|j| {
            joint_names
                .get(j)
                .filter(|s| !s.trim().is_empty())
                .cloned()
                .unwrap_or_else(|| format!("joint {}", j + 1))
        })
        .collect();
    let panels = [
        ("Joint positions", "position q (rad)"),
        ("Joint velocities", "velocity qd (rad/s)"),
        ("Joint accelerations", "acceleration qdd (rad/s^2)"),
    ];
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let root = root.titled(caption, ("sans-serif", 24)).map_err(drawing)?;
        let areas = root.split_evenly((3, 1));
        for ((area, (title, y_label)), series) in areas.iter().zip(panels).zip(&curves) {
            draw_panel(area, (title, y_label), tf, series, &names, &motion.marks)?;
        }
        root.present().map_err(drawing)?;
    }
    Ok(svg)
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    (title, y_label): (&str, &str),
    tf: f64,
    series: &[Vec<(f64, f64)>],
    names: &[String],
    marks: &[f64],
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let (lo, hi) = series
        .iter()
        .flatten()
        .map(|&(_, v)| v)
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = if lo.is_finite() && hi.is_finite() {
        let pad = ((hi - lo) * 0.05).max(1e-3);
        (lo - pad, hi + pad)
    } else {
        (-1.0, 1.0)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..tf, lo..hi)
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 15))
        .x_desc("time t (s)")
        .y_desc(y_label)
        .x_label_formatter(&|v| format!("{v:.2}"))
        .y_label_formatter(&|v| format!("{v:.3}"))
        .draw()
        .map_err(drawing)?;
    let grey = RGBColor(150, 150, 150);
    for &t in marks
        .iter()
        .filter(|t| t.is_finite() && **t > 0.0 && **t < tf)
    {
        chart
            .draw_series(DashedLineSeries::new(
                [(t, lo), (t, hi)],
                6,
                4,
                grey.stroke_width(1),
            ))
            .map_err(drawing)?;
    }
    for (j, (points, name)) in series.iter().zip(names).enumerate() {
        let colour = JOINT_COLOURS[j % JOINT_COLOURS.len()];
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                colour.stroke_width(2),
            ))
            .map_err(drawing)?
            .label(name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 13))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(drawing)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::Trajectory;

    #[test]
    fn three_panels_with_units_and_a_legend_per_joint() {
        let traj = Trajectory::quintic(&[0.0, 0.5, -1.0], &[1.0, -0.5, 0.0], 2.0).unwrap();
        let names = vec!["base".to_owned(), "<shoulder>".to_owned(), String::new()];
        let svg = trajectory_svg(&traj, &names, "A plan").unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        for needle in [
            "A plan",
            "Joint positions",
            "Joint velocities",
            "Joint accelerations",
            "time t (s)",
            "position q (rad)",
            "velocity qd (rad/s)",
            "acceleration qdd (rad/s^2)",
            "\nbase\n</text>",
            // Names are escaped, and a missing one is numbered.
            "\n&lt;shoulder&gt;\n</text>",
            "\njoint 3\n</text>",
        ] {
            assert!(svg.contains(needle), "missing {needle:?}");
        }
        assert!(!svg.contains("<shoulder>"));
        // Three joints in three panels.
        assert!(svg.matches("<polyline").count() >= 9);
    }

    #[test]
    fn a_cycle_spans_its_takt_with_dwells_flat_and_a_line_at_every_waypoint() {
        use crate::planner::OptimizerSpec;
        use crate::planner::cycle::{CycleRequest, Waypoint, plan_cycle};
        use crate::trajectory::PolyFamily;
        let robot = crate::robot::Robot::from_json(include_str!(
            "../../fixtures/robots/food-robot-6dof.json"
        ))
        .unwrap();
        let model = crate::dynamics::RigidBodyModel::new(&robot).unwrap();
        let stop = |q: [f64; 6], dwell_s: f64| Waypoint {
            q: q.to_vec(),
            stop: true,
            dwell_s,
        };
        let req = CycleRequest {
            waypoints: vec![
                stop([0.0, 0.3, -0.6, 0.0, 0.4, 0.0], 0.0),
                stop([0.5, 0.6, -0.3, 0.2, 0.6, 0.5], 0.5),
                stop([0.0, 0.3, -0.6, 0.0, 0.4, 0.0], 0.0),
            ],
            segments: vec![],
            cycle_time_s: Some(4.5),
            energy_model: crate::energy::EnergyModel::Paper,
            optimizer: OptimizerSpec {
                population: 6,
                iterations: 4,
                refine_iterations: 2,
                ..OptimizerSpec::default()
            },
            family: PolyFamily::paper(),
            control_period_s: None,
            sample_period_s: None,
            outside_model_domain: crate::planner::DomainPolicy::Auto,
        };
        let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
        let names = vec!["base".to_owned()];
        let svg = cycle_svg(&cycle, &names).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("Work cycle: 2 segments, 0 fly-by points, 4.500 s"));
        assert!(svg.contains("\nbase\n</text>") && svg.contains("\njoint 6\n</text>"));
        // The waypoints inside the takt (the end of segment 0, the start of segment 1 after
        // the dwell) are marked by dashed lines, drawn as runs of short segments in grey.
        assert!(svg.matches("#969696").count() >= 2 * 3);
        // Six joints in three panels.
        assert!(svg.matches("<polyline").count() >= 18);
        // During the dwell every joint holds still at the waypoint.
        let trajectories = cycle.trajectories().unwrap();
        let (mut q, mut qd, mut qdd) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
        let mid_dwell = cycle.segments[1].start_s - 0.25;
        cycle
            .state_at(&trajectories, mid_dwell, &mut q, &mut qd, &mut qdd)
            .unwrap();
        assert_eq!(q, req.waypoints[1].q);
        assert!(qd.iter().chain(&qdd).all(|v| *v == 0.0));
    }

    #[test]
    fn an_empty_trajectory_is_an_error() {
        let traj = Trajectory {
            duration: 1.0,
            joints: Vec::new(),
        };
        assert!(matches!(
            trajectory_svg(&traj, &[], "x"),
            Err(PlotError::InvalidTrajectory(_))
        ));
    }
}
