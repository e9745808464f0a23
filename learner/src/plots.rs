//! Figures for reports, drawn with `plotters` into both SVG (for the HTML page) and PNG (for
//! papers and slides) from one description, so the two never disagree.
//!
//! A [`Figure`] is a grid of [`Panel`]s; a panel holds [`Series`] of points, each point with
//! an optional spread (mean ± std over trials), drawn as a shaded band around a line or as
//! error bars on markers. Logarithmic axes are drawn by plotting `log10` of the values on a
//! linear axis labelled in the original units, which keeps one drawing path for both scales.
//!
//! Text in the PNG is rasterised with `ab_glyph` from a font compiled into the binary
//! (a subset of DejaVu Sans, `assets/`), so no system font library is needed.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;

/// The shipped font (see `assets/LICENSE-DejaVu.txt`).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");
const FAMILY: &str = "sans-serif";

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing {what}: {message}")]
    Draw { what: String, message: String },
    #[error("the shipped font could not be loaded")]
    Font,
    // Not `source`: the message already carries it, and anyhow would print it twice.
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: PNG encoding: {message}")]
    Png { path: PathBuf, message: String },
}

/// Registers the shipped font once per process; plotters needs it before any text.
fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok { Ok(()) } else { Err(PlotError::Font) }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scale {
    #[default]
    Linear,
    Log,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Style {
    /// A line; spreads are a shaded band.
    #[default]
    Line,
    /// Markers only; spreads are error bars.
    Markers,
    /// Open circles, a little larger: a reference drawn under other markers stays visible.
    OpenMarkers,
    /// A staircase through the points in x order, with markers (a 2D Pareto front, both
    /// objectives minimised).
    Front,
}

/// One point; `spread` is the (low, high) interval around `y` (e.g. mean ± std).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub spread: Option<(f64, f64)>,
}

impl Point {
    pub fn new(x: f64, y: f64) -> Self {
        Self { x, y, spread: None }
    }

    pub fn with_spread(x: f64, y: f64, low: f64, high: f64) -> Self {
        Self {
            x,
            y,
            spread: Some((low, high)),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub label: String,
    pub style: Style,
    /// Index into [`PALETTE`] (taken modulo its length).
    pub color: usize,
    pub points: Vec<Point>,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_scale: Scale,
    pub y_scale: Scale,
    pub series: Vec<Series>,
    /// A horizontal band to shade (e.g. the allowed energy range).
    pub y_band: Option<(f64, f64)>,
    /// Draw the line y = x (learned against exact values).
    pub diagonal: bool,
}

impl Panel {
    /// Whether any series has a point that can be drawn on this panel's axes.
    pub fn has_data(&self) -> bool {
        self.series
            .iter()
            .flat_map(|s| &s.points)
            .any(|p| drawable(p.x, self.x_scale) && drawable(p.y, self.y_scale))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub title: String,
    pub panels: Vec<Panel>,
    pub columns: usize,
    /// Size of one panel in pixels.
    pub panel_size: (u32, u32),
}

impl Figure {
    pub fn new(title: impl Into<String>, panels: Vec<Panel>, columns: usize) -> Self {
        Self {
            title: title.into(),
            panels,
            columns: columns.max(1),
            panel_size: (520, 360),
        }
    }

    fn size(&self) -> (u32, u32) {
        let cols = self.columns.min(self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(self.columns).max(1);
        (
            self.panel_size.0 * cols as u32,
            self.panel_size.1 * rows as u32 + TITLE_HEIGHT,
        )
    }

    /// Writes `<dir>/<stem>.svg` and `<dir>/<stem>.png`; returns their paths.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<[PathBuf; 2], PlotError> {
        ensure_font()?;
        let (w, h) = self.size();
        let svg_path = dir.join(format!("{stem}.svg"));
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
            self.draw(&root, &svg_path)?;
        }
        std::fs::write(&svg_path, svg.as_bytes()).map_err(|error| PlotError::Io {
            path: svg_path.clone(),
            error,
        })?;

        let png_path = dir.join(format!("{stem}.png"));
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
            self.draw(&root, &png_path)?;
        }
        write_png(&png_path, w, h, &rgb)?;
        Ok([svg_path, png_path])
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        path: &Path,
    ) -> Result<(), PlotError> {
        let fail = |e: &dyn std::fmt::Display| PlotError::Draw {
            what: path.display().to_string(),
            message: e.to_string(),
        };
        root.fill(&WHITE).map_err(|e| fail(&e))?;
        let body = root
            .titled(&self.title, (FAMILY, 22))
            .map_err(|e| fail(&e))?;
        let rows = self.panels.len().div_ceil(self.columns).max(1);
        let cells = body.split_evenly((rows, self.columns.min(self.panels.len().max(1))));
        for (panel, cell) in self.panels.iter().zip(&cells) {
            draw_panel(cell, panel).map_err(|e| fail(&e))?;
        }
        root.present().map_err(|e| fail(&e))
    }
}

const TITLE_HEIGHT: u32 = 36;

/// Colours for agents and references (colour-blind friendly "tab10" order).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(40, 40, 40),
];

/// The palette index of the reference (optimiser, exact model) series.
pub const REFERENCE_COLOR: usize = 7;

fn drawable(v: f64, scale: Scale) -> bool {
    v.is_finite() && (scale == Scale::Linear || v > 0.0)
}

fn to_axis(v: f64, scale: Scale) -> f64 {
    match scale {
        Scale::Linear => v,
        Scale::Log => v.log10(),
    }
}

/// The (min, max) of drawable values, padded by 5 % (or widened when degenerate).
fn axis_range(values: impl Iterator<Item = f64>, scale: Scale) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values
        .filter(|&v| drawable(v, scale))
        .map(|v| to_axis(v, scale))
    {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= 1e-12 * (1.0 + lo.abs()) {
        let pad = if lo.abs() > 0.0 { 0.05 * lo.abs() } else { 0.5 };
        return (lo - pad, hi + pad);
    }
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// Tick positions (in axis units) for a range: "nice" 1-2-5 steps on a linear axis; on a
/// log axis whole decades, or 1-2-5 within decades when the range spans less than two.
fn ticks(lo: f64, hi: f64, scale: Scale) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return vec![lo];
    }
    let within = |v: &f64| *v >= lo - 1e-9 * (hi - lo) && *v <= hi + 1e-9 * (hi - lo);
    if scale == Scale::Log && hi - lo >= 2.0 {
        let step = ((hi - lo) / 6.0).ceil().max(1.0);
        let first = (lo / step).ceil() * step;
        return (0..)
            .map(|k| first + k as f64 * step)
            .take_while(|v| *v <= hi)
            .collect();
    }
    if scale == Scale::Log {
        let out: Vec<f64> = (lo.floor() as i32..=hi.ceil() as i32)
            .flat_map(|d| [1.0, 2.0, 5.0].map(|m: f64| f64::from(d) + m.log10()))
            .filter(within)
            .collect();
        if out.len() >= 2 {
            return out;
        }
        // Less than a factor of 2: linear ticks in the original units, placed on the log axis.
        return ticks(10f64.powf(lo), 10f64.powf(hi), Scale::Linear)
            .into_iter()
            .filter(|v| *v > 0.0)
            .map(f64::log10)
            .collect();
    }
    let raw = (hi - lo) / 5.0;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).ceil() * step;
    (0..)
        .map(|k| first + k as f64 * step)
        .take_while(|v| within(v))
        // Snap values like 0.30000000000000004 and -0.0 for the labels.
        .map(|v| if v.abs() < 1e-12 * step { 0.0 } else { v })
        .collect()
}

/// A linear f64 axis with our own tick positions ([`ticks`]); plotters' own f64 axis picks
/// evenly spaced ticks, which on a log-transformed axis fall between the decades.
struct Axis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl Axis {
    fn new(lo: f64, hi: f64, scale: Scale) -> Self {
        Self {
            lo,
            hi,
            ticks: ticks(lo, hi, scale),
        }
    }
}

impl Ranged for Axis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let span = self.hi - self.lo;
        if span == 0.0 {
            return (limit.0 + limit.1) / 2;
        }
        let t = (v - self.lo) / span;
        (f64::from(limit.0) + t * f64::from(limit.1 - limit.0)).round() as i32
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        // Only the bold grid: the light one would repeat plotters' even spacing.
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// Tick label in the panel's original units.
fn tick_label(v: f64, scale: Scale) -> String {
    let x = match scale {
        Scale::Linear => v,
        Scale::Log => 10f64.powf(v),
    };
    compact_number(x)
}

/// Short human number: 0.0123, 1.5e-5, 15000, 2.5e6.
pub fn compact_number(x: f64) -> String {
    if x == 0.0 {
        return "0".into();
    }
    let a = x.abs();
    if !(1e-3..1e6).contains(&a) {
        return format!("{x:.1e}");
    }
    let decimals = (3 - 1 - a.log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (xs, ys) = (panel.x_scale, panel.y_scale);
    let points = || panel.series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = axis_range(points().map(|p| p.x), xs);
    let band = panel.y_band.map(|(a, b)| [a, b]).unwrap_or([f64::NAN; 2]);
    let (y0, y1) = axis_range(
        points()
            .flat_map(|p| {
                let (l, h) = p.spread.unwrap_or((p.y, p.y));
                [p.y, l, h]
            })
            .chain(band),
        ys,
    );
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FAMILY, 16))
        .margin(8)
        .x_label_area_size(38)
        .y_label_area_size(62)
        .build_cartesian_2d(Axis::new(x0, x1, xs), Axis::new(y0, y1, ys))?;
    let x_fmt = |v: &f64| tick_label(*v, xs);
    let y_fmt = |v: &f64| tick_label(*v, ys);
    chart
        .configure_mesh()
        .x_desc(&panel.x_label)
        .y_desc(&panel.y_label)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style((FAMILY, 12))
        .bold_line_style(RGBColor(225, 225, 225))
        .draw()?;

    if let Some((lo, hi)) = panel.y_band {
        let (lo, hi) = (to_axis(lo, ys), to_axis(hi, ys));
        if lo.is_finite() && hi.is_finite() {
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x0, lo), (x1, hi)],
                RGBColor(120, 200, 120).mix(0.2).filled(),
            )))?;
        }
    }
    if panel.diagonal {
        let (lo, hi) = (x0.max(y0), x1.min(y1));
        if lo < hi {
            chart.draw_series(LineSeries::new(
                [(lo, lo), (hi, hi)],
                BLACK.mix(0.5).stroke_width(1),
            ))?;
        }
    }

    let mut labelled = false;
    for s in &panel.series {
        let color = PALETTE[s.color % PALETTE.len()];
        let pts: Vec<Point> = s
            .points
            .iter()
            .filter(|p| drawable(p.x, xs) && drawable(p.y, ys))
            .map(|p| Point {
                x: to_axis(p.x, xs),
                y: to_axis(p.y, ys),
                spread: p
                    .spread
                    .filter(|(l, h)| drawable(*l, ys) && drawable(*h, ys))
                    .map(|(l, h)| (to_axis(l, ys), to_axis(h, ys))),
            })
            .collect();
        if pts.is_empty() {
            continue;
        }
        // A line through one point draws nothing: show it as a marker instead.
        let style = match s.style {
            Style::Line if pts.len() < 2 => Style::Markers,
            other => other,
        };
        let legend_anchor = match style {
            Style::Line => {
                if pts.iter().all(|p| p.spread.is_some()) {
                    let band: Vec<(f64, f64)> = pts
                        .iter()
                        .filter_map(|p| p.spread.map(|(_, h)| (p.x, h)))
                        .chain(
                            pts.iter()
                                .rev()
                                .filter_map(|p| p.spread.map(|(l, _)| (p.x, l))),
                        )
                        .collect();
                    chart.draw_series(std::iter::once(Polygon::new(
                        band,
                        color.mix(0.18).filled(),
                    )))?;
                }
                chart.draw_series(LineSeries::new(
                    pts.iter().map(|p| (p.x, p.y)),
                    color.stroke_width(2),
                ))?
            }
            Style::Markers => {
                chart.draw_series(pts.iter().filter_map(|p| {
                    p.spread
                        .map(|(l, h)| PathElement::new(vec![(p.x, l), (p.x, h)], color))
                }))?;
                chart.draw_series(
                    pts.iter()
                        .map(|p| Circle::new((p.x, p.y), 3, color.filled())),
                )?
            }
            Style::OpenMarkers => {
                chart.draw_series(pts.iter().filter_map(|p| {
                    p.spread
                        .map(|(l, h)| PathElement::new(vec![(p.x, l), (p.x, h)], color))
                }))?;
                chart.draw_series(
                    pts.iter()
                        .map(|p| Circle::new((p.x, p.y), 6, color.stroke_width(2))),
                )?
            }
            Style::Front => {
                let mut sorted = pts.clone();
                sorted.sort_by(|a, b| a.x.total_cmp(&b.x));
                let mut stairs = Vec::with_capacity(2 * sorted.len());
                for (k, p) in sorted.iter().enumerate() {
                    if k > 0 {
                        stairs.push((p.x, sorted[k - 1].y));
                    }
                    stairs.push((p.x, p.y));
                }
                chart.draw_series(LineSeries::new(stairs, color.mix(0.7).stroke_width(1)))?;
                chart.draw_series(
                    sorted
                        .iter()
                        .map(|p| Circle::new((p.x, p.y), 3, color.filled())),
                )?
            }
        };
        if !s.label.is_empty() {
            labelled = true;
            legend_anchor.label(s.label.clone()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 4), (x + 16, y + 4)], color.filled())
            });
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .label_font((FAMILY, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            // A y = x panel's data run along the diagonal: its lower right is free.
            .position(if panel.diagonal {
                SeriesLabelPosition::LowerRight
            } else {
                SeriesLabelPosition::UpperRight
            })
            .draw()?;
    }
    Ok(())
}

fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<(), PlotError> {
    let file = std::fs::File::create(path).map_err(|error| PlotError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    let png_err = |e: png::EncodingError| PlotError::Png {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(png_err)?;
    writer.write_image_data(rgb).map_err(png_err)?;
    writer.finish().map_err(png_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compact_numbers_are_short_and_round_trip_roughly() {
        for x in [0.0123, 1.5e-5, 15000.0, 2.5e6, -0.5, 20.9, 0.05] {
            let s = compact_number(x);
            let back: f64 = s.parse().unwrap();
            assert!((back - x).abs() <= 0.01 * x.abs(), "{x} -> {s}");
            assert!(s.len() <= 8, "{s}");
        }
    }

    #[test]
    fn ticks_are_round_numbers_inside_the_range() {
        // Span 1.86: the 1-2-5 step at or above a fifth of it is 0.5.
        let t = ticks(0.07, 1.93, Scale::Linear);
        assert_eq!(t, [0.5, 1.0, 1.5]);
        let t = ticks(20.4, 22.9, Scale::Linear);
        assert_eq!(t.len(), 5, "{t:?}");
        for (k, v) in t.iter().enumerate() {
            assert!((v - (20.5 + 0.5 * k as f64)).abs() < 1e-12, "{t:?}");
        }
        let t = ticks(-3.0, 3.0, Scale::Linear);
        assert!(
            t.contains(&0.0) && t.iter().all(|v| (-3.0..=3.0).contains(v)),
            "{t:?}"
        );
        // Log axis over five decades: the decades.
        assert_eq!(ticks(-3.2, 1.5, Scale::Log), [-3.0, -2.0, -1.0, 0.0, 1.0]);
        // Over one decade: 1, 2, 5 times the decades (0.1, 0.2, 0.5, 1 here).
        let t: Vec<f64> = ticks(-1.05, 0.1, Scale::Log)
            .iter()
            .map(|v| (10f64.powf(*v) * 1e6).round() / 1e6)
            .collect();
        assert_eq!(t, [0.1, 0.2, 0.5, 1.0]);
        // A narrow log range still gets at least two ticks.
        assert!(ticks(1.30, 1.45, Scale::Log).len() >= 2);
    }

    #[test]
    fn ranges_pad_and_ignore_undrawable_values() {
        let (lo, hi) = axis_range([1.0, 3.0, f64::NAN].into_iter(), Scale::Linear);
        assert!((lo - 0.9).abs() < 1e-12 && (hi - 3.1).abs() < 1e-12);
        // Log scale: non-positive values cannot be drawn; the range is in decades.
        let (lo, hi) = axis_range([0.0, 0.01, 1.0].into_iter(), Scale::Log);
        assert!((lo - (-2.1)).abs() < 1e-12 && (hi - 0.1).abs() < 1e-12);
        // Nothing drawable: a unit range; a single value: widened around it.
        assert_eq!(
            axis_range([f64::NAN].into_iter(), Scale::Linear),
            (0.0, 1.0)
        );
        let (lo, hi) = axis_range([20.0].into_iter(), Scale::Linear);
        assert!(lo < 20.0 && hi > 20.0);
    }

    #[test]
    fn figure_writes_svg_and_a_decodable_png() {
        let dir = tempfile::tempdir().unwrap();
        let series = |label: &str, color, style| Series {
            label: label.into(),
            style,
            color,
            points: (1..20)
                .map(|i| {
                    let x = f64::from(i);
                    Point::with_spread(x, 1.0 / x, 0.8 / x, 1.2 / x)
                })
                .collect(),
        };
        let panels = vec![
            Panel {
                title: "linear δ".into(),
                x_label: "step".into(),
                y_label: "heat (W)".into(),
                series: vec![series("TD3", 0, Style::Line)],
                y_band: Some((0.2, 0.4)),
                ..Panel::default()
            },
            Panel {
                title: "log".into(),
                x_scale: Scale::Log,
                y_scale: Scale::Log,
                series: vec![
                    series("LC-TD3", 1, Style::Markers),
                    series("front", 2, Style::Front),
                ],
                diagonal: true,
                ..Panel::default()
            },
        ];
        let fig = Figure::new("test figure", panels, 2);
        let [svg, png] = fig.write(dir.path(), "fig").unwrap();
        std::fs::copy(&png, "/tmp/fig.png").unwrap();
        std::fs::copy(&svg, "/tmp/fig.svg").unwrap();
        let svg_text = std::fs::read_to_string(svg).unwrap();
        assert!(svg_text.starts_with("<svg") && svg_text.contains("test figure"));
        assert!(svg_text.contains("LC-TD3"));
        // Decode the PNG: the right size, and not a blank page (some non-white pixels).
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), fig.size());
        let dark = buf[..info.buffer_size()]
            .chunks(3)
            .filter(|p| p.iter().all(|&c| c < 100))
            .count();
        assert!(dark > 500, "only {dark} dark pixels");
    }
}
