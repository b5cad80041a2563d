//! Line charts as SVG: the run curves (J, ||grad J||, estimation error), one or more series,
//! each with an optional shaded band (a spread over seeds).

use plotters::prelude::*;
use std::path::Path;

pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// (x, low, high) of a shaded band around the line.
    pub band: Option<Vec<(f64, f64, f64)>>,
}

pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub log_y: bool,
    /// Horizontal reference lines (label, y).
    pub references: Vec<(String, f64)>,
    /// Vertical lines at the iterations where a membership epoch begins (agents left or
    /// joined, edges changed).
    pub changes: Vec<f64>,
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Writes the chart to `path` (SVG).
/// A y tick label with at most 4 significant digits (log axes otherwise print values such as
/// 0.30000000000000004).
fn tick(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    if (1e-3..1e4).contains(&v.abs()) {
        let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            &s
        };
        s.to_string()
    } else {
        format!("{v:.2e}")
    }
}

/// 1, 2, 2.5 or 5 times a power of ten, at least `raw`.
fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * p)
        .find(|&s| s >= raw * (1.0 - 1e-12))
        .unwrap_or(10.0 * p)
}

pub fn line_chart(path: &Path, chart: &Chart, series: &[Series]) -> Result<(), String> {
    let finite = |v: f64| v.is_finite() && (!chart.log_y || v > 0.0);
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for s in series {
        for &(x, y) in &s.points {
            if finite(y) {
                xs.push(x);
                ys.push(y);
            }
        }
        for &(x, lo, hi) in s.band.iter().flatten() {
            xs.push(x);
            ys.extend([lo, hi].into_iter().filter(|&v| finite(v)));
        }
    }
    ys.extend(chart.references.iter().map(|r| r.1).filter(|&v| finite(v)));
    if xs.is_empty() || ys.is_empty() {
        return Err(format!("{}: nothing to plot", path.display()));
    }
    let (x0, x1) = (
        xs.iter().copied().fold(f64::INFINITY, f64::min),
        xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let (mut y0, mut y1) = (
        ys.iter().copied().fold(f64::INFINITY, f64::min),
        ys.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let mut y_labels = 10;
    let mut y_step = None;
    if !chart.log_y && y1 - y0 <= 1e-9 * y1.abs().max(1.0) {
        // A constant series: a visible band around it.
        let half = (y1.abs() * 0.05).max(0.05);
        y0 -= half;
        y1 += half;
    }
    if chart.log_y {
        y0 /= 1.5;
        y1 *= 1.5;
    } else {
        // Both ends of the axis on a labelled tick, so the labels span all the data (a curve
        // that ends above the last label cannot be read off).
        let step = nice_step((y1 - y0).max(y1.abs() * 1e-6).max(1e-9) / 6.0);
        y0 = (y0 / step).floor() * step;
        y1 = (y1 / step).ceil() * step;
        if y1 - y0 < step * 1.5 {
            y1 += step;
        }
        y_labels = ((y1 - y0) / step).round() as usize + 1;
        y_step = Some(step);
    }
    // Linear axes: as many decimals as the step needs (labels 1.668, 1.670, ... not 1.67 twice).
    let y_label = |y: f64| match y_step {
        Some(step) if (1e-4..1e5).contains(&step) && y.abs() < 1e6 => {
            // The fewest decimals that write the step exactly (0.25 -> 2, 0.002 -> 3, 5 -> 0).
            let decimals = (0..10)
                .find(|&d| {
                    let x = step * 10f64.powi(d as i32);
                    (x - x.round()).abs() < 1e-6 * x.max(1.0)
                })
                .unwrap_or(10);
            let v = if y.abs() < step * 1e-6 { 0.0 } else { y };
            format!("{v:.decimals$}")
        }
        _ => tick(y),
    };
    let root = SVGBackend::new(path, (900, 540)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<std::io::Error>| format!("{}: {e}", path.display());
    root.fill(&WHITE).map_err(e)?;
    macro_rules! draw {
        ($y_range:expr) => {{
            let mut ctx = ChartBuilder::on(&root)
                .caption(chart.title, ("sans-serif", 22))
                .margin(14)
                .x_label_area_size(44)
                .y_label_area_size(80)
                .build_cartesian_2d(x0..x1, $y_range)
                .map_err(e)?;
            ctx.configure_mesh()
                .y_labels(y_labels)
                .x_desc(chart.x_label)
                .y_desc(chart.y_label)
                .axis_desc_style(("sans-serif", 18))
                .label_style(("sans-serif", 14))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&|y| y_label(*y))
                .draw()
                .map_err(e)?;
            for (k, s) in series.iter().enumerate() {
                let color = PALETTE[k % PALETTE.len()];
                if let Some(band) = &s.band {
                    let mut poly: Vec<(f64, f64)> = band
                        .iter()
                        .filter(|b| finite(b.1))
                        .map(|b| (b.0, b.1))
                        .collect();
                    poly.extend(
                        band.iter()
                            .rev()
                            .filter(|b| finite(b.2))
                            .map(|b| (b.0, b.2)),
                    );
                    ctx.draw_series(std::iter::once(Polygon::new(poly, color.mix(0.2).filled())))
                        .map_err(e)?;
                }
                let pts: Vec<(f64, f64)> =
                    s.points.iter().copied().filter(|p| finite(p.1)).collect();
                ctx.draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(e)?
                    .label(s.name.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
            }
            for (label, y) in &chart.references {
                let y = *y;
                ctx.draw_series(LineSeries::new(
                    vec![(x0, y), (x1, y)],
                    BLACK.mix(0.6).stroke_width(1),
                ))
                .map_err(e)?
                .label(label.clone())
                .legend(move |(x, yy)| {
                    PathElement::new(vec![(x, yy), (x + 20, yy)], BLACK.mix(0.6))
                });
            }
            for (k, &x) in chart.changes.iter().enumerate() {
                let grey = BLACK.mix(0.35);
                let line = ctx
                    .draw_series(LineSeries::new(
                        vec![(x, y0), (x, y1)],
                        grey.stroke_width(1),
                    ))
                    .map_err(e)?;
                if k == 0 {
                    line.label("membership change")
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey));
                }
            }
            ctx.configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerRight)
                .draw()
                .map_err(e)?;
        }};
    }
    if chart.log_y {
        draw!((y0..y1).log_scale());
    } else {
        draw!(y0..y1);
    }
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The y tick labels of an SVG written by `line_chart`, as numbers.
    fn y_labels(svg: &str) -> Vec<f64> {
        svg.split("<text")
            .filter(|t| t.contains("text-anchor=\"end\"") || t.contains("x=\"84\""))
            .filter_map(|t| t.split('>').nth(1)?.split('<').next()?.trim().parse().ok())
            .collect()
    }

    #[test]
    fn the_labels_span_the_whole_range_of_the_data() {
        let dir = std::env::temp_dir().join(format!("dscp-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // The default launch's J: -2.594 at t = 0, rising to -1.72 (and some other ranges).
        for (lo, hi) in [
            (-2.594, -1.72),
            (1.669, 1.681),
            (0.0, 3.2e-4),
            (-3.49, -2.09),
            (5.0, 5.0),
        ] {
            let path = dir.join("J.svg");
            let points = (0..=20)
                .map(|k| (k as f64 * 1000.0, lo + (hi - lo) * k as f64 / 20.0))
                .collect();
            let chart = Chart {
                title: "J",
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: vec![],
                changes: vec![],
            };
            line_chart(
                &path,
                &chart,
                &[Series {
                    name: "DSCP".into(),
                    points,
                    band: None,
                }],
            )
            .unwrap();
            let labels = y_labels(&std::fs::read_to_string(&path).unwrap());
            assert!(labels.len() >= 3, "{lo}..{hi}: labels {labels:?}");
            let (min, max) = labels
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            assert!(
                min <= lo && max >= hi,
                "{lo}..{hi}: the labels {labels:?} do not span the data"
            );
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
