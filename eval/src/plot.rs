//! PNG line charts for the reports (plotters' bitmap backend, text drawn with a TrueType font found
//! on the machine).
//!
//! **Invariant**: plotting never decides anything: every number drawn comes from a JSON/CSV file
//! written next to the PNG.

use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(
        "no TrueType font found for plot labels (looked at {0}); install fonts-dejavu-core or set UBRL_FONT to a .ttf file"
    )]
    NoFont(String),
    #[error("drawing {path}: {msg}")]
    Draw { path: String, msg: String },
}

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Register a font as "sans-serif" once per process.
fn ensure_font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let env = std::env::var("UBRL_FONT").ok();
        let paths: Vec<String> = env
            .iter()
            .cloned()
            .chain(FONT_CANDIDATES.iter().map(|s| s.to_string()))
            .collect();
        for p in &paths {
            if let Ok(bytes) = std::fs::read(p) {
                // plotters keeps a reference for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(paths.join(", "))
    })
    .clone()
    .map_err(PlotError::NoFont)
}

/// One line of a chart, optionally with a vertical interval at every point.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub intervals: Option<Vec<(f64, f64)>>,
    /// A reference line (baseline, true value): dashed and black.
    pub dashed: bool,
}

impl Series {
    pub fn new(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.to_string(),
            points,
            intervals: None,
            dashed: false,
        }
    }

    pub fn with_intervals(mut self, iv: Vec<(f64, f64)>) -> Series {
        self.intervals = Some(iv);
        self
    }

    pub fn dashed(mut self) -> Series {
        self.dashed = true;
        self
    }
}

/// A titled chart with axis labels.
#[derive(Clone, Debug)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

const PALETTE: [RGBColor; 10] = [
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

fn bounds(chart: &Chart) -> ((f64, f64), (f64, f64)) {
    let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
    let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &chart.series {
        for &(x, y) in &s.points {
            xs = (xs.0.min(x), xs.1.max(x));
            ys = (ys.0.min(y), ys.1.max(y));
        }
        for &(lo, hi) in s.intervals.iter().flatten() {
            ys = (ys.0.min(lo), ys.1.max(hi));
        }
    }
    if !xs.0.is_finite() {
        xs = (0.0, 1.0);
        ys = (0.0, 1.0);
    }
    if xs.1 - xs.0 < 1e-12 {
        xs = (xs.0 - 1.0, xs.1 + 1.0);
    }
    let ys = chart.y_range.unwrap_or_else(|| {
        let pad = ((ys.1 - ys.0) * 0.08).max(1e-3);
        (ys.0 - pad, ys.1 + pad)
    });
    let xpad = (xs.1 - xs.0) * 0.03;
    ((xs.0 - xpad, xs.1 + xpad), ys)
}

/// Draw `chart` into the PNG at `path` (1000 × 600 pixels).
pub fn line_chart(path: &Path, chart: &Chart) -> Result<(), PlotError> {
    ensure_font()?;
    let err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        msg: e.to_string(),
    };
    let ((x0, x1), (y0, y1)) = bounds(chart);
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut cc = ChartBuilder::on(&root)
        .margin(15)
        .caption(chart.title.as_str(), ("sans-serif", 24))
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    cc.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .label_style(("sans-serif", 15))
        .x_label_formatter(&|x| {
            if x.abs() >= 100.0 {
                format!("{x:.0}")
            } else {
                format!("{x:.2}")
            }
        })
        .draw()
        .map_err(|e| err(&e))?;
    for (i, s) in chart.series.iter().enumerate() {
        // Reference lines are black, so they never share a colour with a data series.
        let color = if s.dashed {
            RGBColor(0, 0, 0)
        } else {
            PALETTE[i % PALETTE.len()]
        };
        let style = ShapeStyle::from(&color).stroke_width(2);
        let anno = if s.dashed {
            cc.draw_series(DashedLineSeries::new(s.points.iter().copied(), 8, 6, style))
                .map_err(|e| err(&e))?
        } else {
            cc.draw_series(LineSeries::new(s.points.iter().copied(), style))
                .map_err(|e| err(&e))?
        };
        anno.label(s.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        if !s.dashed {
            cc.draw_series(s.points.iter().map(|&(x, y)| Circle::new((x, y), 3, color.filled())))
                .map_err(|e| err(&e))?;
        }
        if let Some(iv) = &s.intervals {
            cc.draw_series(
                s.points
                    .iter()
                    .zip(iv)
                    .map(|(&(x, _), &(lo, hi))| PathElement::new(vec![(x, lo), (x, hi)], color.stroke_width(1))),
            )
            .map_err(|e| err(&e))?;
        }
    }
    cc.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Draw a chart if a font is available; otherwise say why not (the data files are still written).
pub fn try_line_chart(path: &Path, chart: &Chart) -> Option<String> {
    match line_chart(path, chart) {
        Ok(()) => None,
        Err(e) => Some(format!("{e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_when_a_font_exists() {
        let dir = std::env::temp_dir().join(format!("ubrl-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("c.png");
        let chart = Chart {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series::new("a", vec![(0.0, 0.2), (1.0, 0.5)]).with_intervals(vec![(0.1, 0.3), (0.4, 0.6)]),
                Series::new("b", vec![(0.0, 0.4), (1.0, 0.4)]).dashed(),
            ],
        };
        match line_chart(&p, &chart) {
            Ok(()) => {
                let bytes = std::fs::read(&p).unwrap();
                assert_eq!(&bytes[1..4], b"PNG");
            }
            // A machine without fonts gets the documented error, not a panic; the test says it
            // drew nothing where CI shows it.
            Err(PlotError::NoFont(why)) => {
                assert!(PlotError::NoFont(why.clone()).to_string().contains("UBRL_FONT"));
                cli::skip_test("plot::tests (drawing)", &format!("no font ({why})"));
            }
            Err(e) => panic!("{e}"),
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
