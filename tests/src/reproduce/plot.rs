//! PNG line charts for the reproduction report. Text is drawn with a bundled DejaVu Sans
//! (`tests/assets/`, Bitstream Vera licence), so no system font library is needed.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

static FONT: Once = Once::new();

fn ensure_font() {
    FONT.call_once(|| {
        // Registration only fails on a malformed font, and the font is compiled in.
        let _ = register_font(
            "sans-serif",
            FontStyle::Normal,
            include_bytes!("../../assets/DejaVuSans.ttf"),
        );
    });
}

/// One named curve.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
        }
    }
}

/// Axis scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scale {
    Linear,
    Log,
}

/// A chart: title, axis labels, scales.
#[derive(Debug, Clone)]
pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub x_scale: Scale,
    pub y_scale: Scale,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(80, 80, 80),
];

fn range(values: impl Iterator<Item = f64>, log: bool) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return if log { (0.1, 1.0) } else { (0.0, 1.0) };
    }
    if log {
        (lo * 0.8, hi * 1.25)
    } else if hi - lo < 1e-12 {
        (lo - 1.0, hi + 1.0)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

/// Tick labels short enough for the axis (plotters prints log-axis ticks at full
/// floating-point precision otherwise).
fn tick(v: &f64) -> String {
    let a = v.abs();
    let text = if a == 0.0 {
        String::from("0")
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.0e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    };
    if text.contains('.') && !text.contains('e') {
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        text
    }
}

type DrawResult<T> = Result<T, Box<dyn std::error::Error>>;

fn draw_series<'a, DB: DrawingBackend + 'a, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    series: &[Series],
) -> DrawResult<()>
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
    DB::ErrorType: 'static,
{
    for (i, s) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        chart
            .draw_series(LineSeries::new(
                s.points
                    .iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite()),
                colour.stroke_width(2),
            ))?
            .label(s.name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    Ok(())
}

/// Axes, labels and the curves on a built chart of any scale.
fn mesh_and_series<'a, DB: DrawingBackend + 'a, X, Y>(
    mut c: ChartContext<'a, DB, Cartesian2d<X, Y>>,
    chart: &Chart<'_>,
    series: &[Series],
) -> DrawResult<()>
where
    X: Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
    DB::ErrorType: 'static,
{
    c.configure_mesh()
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .label_style(("sans-serif", 13))
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .draw()?;
    draw_series(&mut c, series)
}

/// Writes `series` as a PNG line chart at `path` (900 x 480 pixels).
pub fn line_chart(path: &Path, chart: &Chart<'_>, series: &[Series]) -> DrawResult<()> {
    ensure_font();
    let root = BitMapBackend::new(path, (900, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let xs = || series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let ys = || series.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let (x0, x1) = range(xs(), chart.x_scale == Scale::Log);
    let (y0, y1) = range(ys(), chart.y_scale == Scale::Log);
    let mut builder = ChartBuilder::on(&root);
    builder
        .caption(chart.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(64);
    match (chart.x_scale, chart.y_scale) {
        (Scale::Linear, Scale::Linear) => {
            mesh_and_series(builder.build_cartesian_2d(x0..x1, y0..y1)?, chart, series)?
        }
        (Scale::Log, Scale::Linear) => mesh_and_series(
            builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)?,
            chart,
            series,
        )?,
        (Scale::Linear, Scale::Log) => mesh_and_series(
            builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())?,
            chart,
            series,
        )?,
        (Scale::Log, Scale::Log) => mesh_and_series(
            builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?,
            chart,
            series,
        )?,
    }
    root.present()?;
    Ok(())
}

/// Every `step`-th point of a trace, so a 20 s trace at 1 kHz stays a light PNG.
pub fn decimate(points: impl Iterator<Item = (f64, f64)>, step: usize) -> Vec<(f64, f64)> {
    points.step_by(step.max(1)).collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_every_scale() {
        let dir = std::env::temp_dir().join(format!("rehabexos-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let s = vec![Series::new(
            "x^2",
            (1..50).map(|i| (i as f64, (i * i) as f64)).collect(),
        )];
        for (i, (xs, ys)) in [
            (Scale::Linear, Scale::Linear),
            (Scale::Log, Scale::Linear),
            (Scale::Linear, Scale::Log),
            (Scale::Log, Scale::Log),
        ]
        .into_iter()
        .enumerate()
        {
            let path = dir.join(format!("p{i}.png"));
            let chart = Chart {
                title: "test",
                x_label: "x",
                y_label: "y",
                x_scale: xs,
                y_scale: ys,
            };
            line_chart(&path, &chart, &s).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(&bytes[1..4], b"PNG");
            assert!(bytes.len() > 2000);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
