//! Figures for reports, drawn with `plotters` into both SVG and PNG from one description, so
//! the two never disagree, and sized for a paper: a figure is `width_in` inches wide, its
//! text is set in points at that width (8 pt at least), and the PNG has `dpi` pixels per
//! inch. Both files share one pixel canvas; the SVG states its size in inches, so it prints
//! at the width it was laid out for.
//!
//! A [`Figure`] is a grid of [`Panel`]s with one legend below them (outside every data area)
//! and a note line (e.g. "mean ± std, n = 3 trials"). A panel holds [`Series`] of points,
//! each point with an optional spread, drawn as a shaded band around a line or as error bars
//! on markers, plus reference lines, a shaded band and reference boxes, each named in the
//! legend. Logarithmic axes are drawn by plotting `log10` of the values on a linear axis
//! labelled in powers of ten, which keeps one drawing path for both scales.
//!
//! Text in the PNG is rasterised here with `ab_glyph` from a font compiled into the binary
//! (a subset of DejaVu Sans, `assets/`): plotters' own ab_glyph path drops each glyph's side
//! bearing and rounds every pen position, which spaces letters unevenly.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
// Not `BackendStyle` by name: in scope it would clash with `Color::stroke_width`.
use plotters_backend::{
    BackendColor, BackendCoord, BackendTextStyle, DrawingErrorKind, FontTransform,
};

/// The shipped font (see `assets/LICENSE-DejaVu.txt`).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");
/// The name text is registered and written under: the SVG names the shipped font, so a
/// viewer that has DejaVu Sans shows what the PNG shows.
const FAMILY: &str = "DejaVu Sans";
/// What the SVG's text elements ask for: the shipped font, else any sans-serif.
const SVG_FAMILY: &str = "DejaVu Sans, Bitstream Vera Sans, Verdana, sans-serif";

/// Text sizes in points at the figure's width.
const TEXT_PT: f64 = 8.0;
const TITLE_PT: f64 = 8.5;
/// plotters writes an SVG font-size of a text style's size divided by this (and lays text out
/// for it); the PNG renderer follows it, so a style of `pt · 1.24` is `pt` in both files.
const PLOTTERS_EM: f64 = 1.24;

/// The text style size for `points` at `px_per_pt`: rounded up to whole pixels, because some
/// of plotters' paths (axis descriptions) truncate it to an integer.
fn style_size(points: f64, px_per_pt: f64) -> f64 {
    (points * px_per_pt * PLOTTERS_EM).ceil()
}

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
    #[error("{0}")]
    BadSize(String),
}

fn font() -> Result<&'static FontRef<'static>, PlotError> {
    static PARSED: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    PARSED
        .get_or_init(|| FontRef::try_from_slice(FONT).ok())
        .as_ref()
        .ok_or(PlotError::Font)
}

/// Registers the shipped font once per process; plotters needs it before any text.
fn ensure_font() -> Result<&'static FontRef<'static>, PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok { font() } else { Err(PlotError::Font) }
}

/// ab_glyph scales a font by its ascent-to-descent height; this is the scale whose em is `em`.
fn px_scale(f: &FontRef<'_>, em: f64) -> PxScale {
    let upem = f.units_per_em().unwrap_or(2048.0);
    PxScale::from(em as f32 * f.height_unscaled() / upem)
}

/// Advance width of `text` at an em of `em` pixels, kerning included.
fn text_width(f: &FontRef<'_>, text: &str, em: f64) -> f64 {
    let sf = f.as_scaled(px_scale(f, em));
    let mut w = 0.0f32;
    let mut prev = None;
    for c in text.chars() {
        let id = sf.glyph_id(c);
        if let Some(p) = prev {
            w += sf.kern(p, id);
        }
        w += sf.h_advance(id);
        prev = Some(id);
    }
    f64::from(w)
}

/// The font's x-height over its em (a browser's `1ex`), from the outline of "x".
fn x_height(f: &FontRef<'_>) -> f64 {
    let upem = f64::from(f.units_per_em().unwrap_or(2048.0));
    f.outline(f.glyph_id('x'))
        .map(|o| f64::from(o.bounds.max.y - o.bounds.min.y).abs() / upem)
        .unwrap_or(0.55)
}

/// The PNG backend: plotters' bitmap backend with text drawn by [`draw_text`] instead.
struct PngBackend<'a> {
    inner: BitMapBackend<'a>,
    font: &'static FontRef<'static>,
}

impl DrawingBackend for PngBackend<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }
    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_path(path, style)
    }
    fn draw_circle<S: plotters_backend::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        (iw, ih): (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, (iw, ih), src)
    }

    /// Glyphs at their exact (sub-pixel) pen positions with their side bearings, kerned, and
    /// placed like the SVG backend places text: the same em (`size / 1.24`), the same anchors
    /// (baseline 0.76 em below a top anchor, 0.5 ex below a centre one, 0.5 ex above a bottom
    /// one) and the same rotations about the anchor.
    fn draw_text<T: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let f = self.font;
        let em = style.size() / PLOTTERS_EM;
        let scale = px_scale(f, em);
        let sf = f.as_scaled(scale);
        let width = text_width(f, text, em);
        let anchor = style.anchor();
        let mut pen = match anchor.h_pos {
            HPos::Left => 0.0,
            HPos::Center => -width / 2.0,
            HPos::Right => -width,
        };
        let ex = x_height(f) * em;
        let baseline = match anchor.v_pos {
            VPos::Top => 0.76 * em,
            VPos::Center => 0.5 * ex,
            VPos::Bottom => -0.5 * ex,
        };
        let trans: FontTransform = style.transform();
        let mut prev = None;
        let mut pixels = Vec::new();
        for c in text.chars() {
            let id = sf.glyph_id(c);
            if let Some(p) = prev {
                pen += f64::from(sf.kern(p, id));
            }
            let glyph = id.with_scale_and_position(scale, point(pen as f32, baseline as f32));
            if let Some(outline) = f.outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|x, y, coverage| {
                    pixels.push((
                        b.min.x as i32 + x as i32,
                        b.min.y as i32 + y as i32,
                        coverage,
                    ))
                });
            }
            pen += f64::from(sf.h_advance(id));
            prev = Some(id);
        }
        for (x, y, coverage) in pixels {
            if coverage <= 0.0 {
                continue;
            }
            let (x, y) = trans.transform(x, y);
            self.inner.draw_pixel(
                (pos.0 + x, pos.1 + y),
                BackendColor {
                    alpha: color.alpha * f64::from(coverage.min(1.0)),
                    rgb: color.rgb,
                },
            )?;
        }
        Ok(())
    }
}

/// How large a figure is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// The figure's width in inches; text sizes are points at this width.
    pub width_in: f64,
    /// PNG pixels per inch (also the SVG's pixel grid).
    pub dpi: f64,
}

impl Default for RenderOptions {
    /// A single column of a two-column paper at print resolution.
    fn default() -> Self {
        Self {
            width_in: 3.5,
            dpi: 300.0,
        }
    }
}

impl RenderOptions {
    /// Checks the ranges a figure can be laid out in (the error names the option).
    pub fn validate(&self) -> Result<(), PlotError> {
        if !(self.width_in.is_finite() && (1.5..=20.0).contains(&self.width_in)) {
            return Err(PlotError::BadSize(format!(
                "--figure-width-in {} is outside 1.5 to 20 inches",
                self.width_in
            )));
        }
        if !(self.dpi.is_finite() && (50.0..=1200.0).contains(&self.dpi)) {
            return Err(PlotError::BadSize(format!(
                "--dpi {} is outside 50 to 1200",
                self.dpi
            )));
        }
        Ok(())
    }

    fn px_per_pt(&self) -> f64 {
        self.dpi / 72.0
    }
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
    /// The legend entry; empty for none.
    pub label: String,
    pub style: Style,
    /// Index into [`PALETTE`] (taken modulo its length).
    pub color: usize,
    pub points: Vec<Point>,
}

/// A horizontal reference line (e.g. the optimum's heat), dashed, named in the legend.
#[derive(Debug, Clone, PartialEq)]
pub struct RefLine {
    pub label: String,
    pub y: f64,
}

/// A shaded horizontal band (e.g. the allowed energy range), named in the legend.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub label: String,
    pub low: f64,
    pub high: f64,
}

/// An outlined rectangle (e.g. the hypervolume box), named in the legend.
#[derive(Debug, Clone, PartialEq)]
pub struct RefBox {
    pub label: String,
    pub x: (f64, f64),
    pub y: (f64, f64),
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_scale: Scale,
    pub y_scale: Scale,
    pub series: Vec<Series>,
    pub y_band: Option<Band>,
    pub ref_lines: Vec<RefLine>,
    pub ref_boxes: Vec<RefBox>,
    /// Draw the line y = x (learned against exact values), with this legend entry.
    pub diagonal: Option<String>,
    /// Names for x = 0, 1, 2, … (e.g. coefficient terms): the x ticks are those integers.
    pub x_tick_names: Vec<String>,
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
    /// What the figure shows; not drawn (the page's caption carries it, so it is not said
    /// twice), but kept for that caption.
    pub title: String,
    pub panels: Vec<Panel>,
    pub columns: usize,
    /// Panel height over panel width.
    pub aspect: f64,
    /// A line under the legend, e.g. "mean ± std, n = 3 trials".
    pub note: Option<String>,
}

/// A legend entry's sample.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Swatch {
    Line(RGBColor, bool),
    Markers(RGBColor),
    OpenMarkers(RGBColor),
    Front(RGBColor),
    Dashed(RGBColor),
    Fill(RGBColor),
    Outline(RGBColor),
}

/// The canvas, in pixels, and the figure's lengths in pixels derived from points.
struct Layout {
    width: u32,
    height: u32,
    cell: (u32, u32),
    grid_height: u32,
    pt: f64,
    legend: Vec<Vec<(Swatch, String, f64)>>,
    note_lines: Vec<String>,
}

impl Figure {
    pub fn new(title: impl Into<String>, panels: Vec<Panel>, columns: usize) -> Self {
        Self {
            title: title.into(),
            panels,
            columns: columns.max(1),
            aspect: 0.8,
            note: None,
        }
    }

    pub fn with_note(mut self, note: impl Into<String>) -> Self {
        self.note = Some(note.into());
        self
    }

    fn columns_used(&self) -> usize {
        self.columns.min(self.panels.len().max(1))
    }

    /// Legend entries of every panel, each label once, in order of appearance.
    fn legend_entries(&self) -> Vec<(Swatch, String)> {
        let mut out: Vec<(Swatch, String)> = Vec::new();
        let mut push = |s: Swatch, label: &str| {
            if !label.is_empty() && !out.iter().any(|(_, l)| l == label) {
                out.push((s, label.to_string()));
            }
        };
        for p in &self.panels {
            for s in &p.series {
                let color = PALETTE[s.color % PALETTE.len()];
                let banded = s.points.iter().any(|p| p.spread.is_some());
                let swatch = match s.style {
                    Style::Line => Swatch::Line(color, banded),
                    Style::Markers => Swatch::Markers(color),
                    Style::OpenMarkers => Swatch::OpenMarkers(color),
                    Style::Front => Swatch::Front(color),
                };
                push(swatch, &s.label);
            }
            for r in &p.ref_lines {
                push(Swatch::Dashed(REFERENCE), &r.label);
            }
            if let Some(b) = &p.y_band {
                push(Swatch::Fill(BAND), &b.label);
            }
            for b in &p.ref_boxes {
                push(Swatch::Outline(BOX), &b.label);
            }
            if let Some(d) = &p.diagonal {
                push(Swatch::Line(DIAGONAL, false), d);
            }
        }
        out
    }

    fn layout(&self, opts: &RenderOptions, f: &FontRef<'_>) -> Layout {
        let pt = opts.px_per_pt();
        let width = (opts.width_in * opts.dpi).round().max(1.0) as u32;
        let cols = self.columns_used() as u32;
        let rows = self.panels.len().div_ceil(self.columns).max(1) as u32;
        let cell_w = width / cols;
        let cell = (cell_w, (f64::from(cell_w) * self.aspect).round() as u32);
        let grid_height = cell.1 * rows;

        // Legend rows: entries flow left to right and wrap at the figure's width.
        let em = TEXT_PT * pt;
        let (left, swatch_w, gap, spacing) = (4.0 * pt, 14.0 * pt, 3.0 * pt, 9.0 * pt);
        let usable = f64::from(width) - 2.0 * left;
        let mut legend: Vec<Vec<(Swatch, String, f64)>> = Vec::new();
        let mut row_w = 0.0;
        for (swatch, label) in self.legend_entries() {
            let w = swatch_w + gap + text_width(f, &label, em);
            if legend.is_empty() || (row_w > 0.0 && row_w + spacing + w > usable) {
                legend.push(Vec::new());
                row_w = 0.0;
            }
            if row_w > 0.0 {
                row_w += spacing;
            }
            if let Some(row) = legend.last_mut() {
                row.push((swatch, label, w));
            }
            row_w += w;
        }
        // The note, wrapped at word boundaries.
        let mut note_lines: Vec<String> = Vec::new();
        if let Some(note) = &self.note {
            for word in note.split(' ') {
                match note_lines.last_mut() {
                    Some(line) if text_width(f, &format!("{line} {word}"), em) <= usable => {
                        line.push(' ');
                        line.push_str(word);
                    }
                    _ => note_lines.push(word.to_string()),
                }
            }
        }
        let line_h = 11.0 * pt;
        let extra = (legend.len() + note_lines.len()) as f64 * line_h
            + if legend.is_empty() && note_lines.is_empty() {
                0.0
            } else {
                4.0 * pt
            };
        Layout {
            width: cell_w * cols,
            height: grid_height + extra.ceil() as u32,
            cell,
            grid_height,
            pt,
            legend,
            note_lines,
        }
    }

    /// Pixel size of the canvas at these options.
    pub fn size(&self, opts: &RenderOptions) -> Result<(u32, u32), PlotError> {
        let l = self.layout(opts, ensure_font()?);
        Ok((l.width, l.height))
    }

    /// Writes `<dir>/<stem>.svg` and `<dir>/<stem>.png`; returns their paths.
    pub fn write(
        &self,
        dir: &Path,
        stem: &str,
        opts: &RenderOptions,
    ) -> Result<[PathBuf; 2], PlotError> {
        opts.validate()?;
        let f = ensure_font()?;
        let layout = self.layout(opts, f);
        let (w, h) = (layout.width, layout.height);
        let svg_path = dir.join(format!("{stem}.svg"));
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
            self.draw(&root, &layout, f, &svg_path)?;
        }
        let svg = physical_svg(&svg, w, h, opts);
        std::fs::write(&svg_path, svg.as_bytes()).map_err(|error| PlotError::Io {
            path: svg_path.clone(),
            error,
        })?;

        let png_path = dir.join(format!("{stem}.png"));
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        {
            let backend = PngBackend {
                inner: BitMapBackend::with_buffer(&mut rgb, (w, h)),
                font: f,
            };
            let root = backend.into_drawing_area();
            self.draw(&root, &layout, f, &png_path)?;
        }
        write_png(&png_path, w, h, &rgb, opts.dpi)?;
        Ok([svg_path, png_path])
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        layout: &Layout,
        f: &FontRef<'_>,
        path: &Path,
    ) -> Result<(), PlotError> {
        let fail = |e: &dyn std::fmt::Display| PlotError::Draw {
            what: path.display().to_string(),
            message: e.to_string(),
        };
        root.fill(&WHITE).map_err(|e| fail(&e))?;
        let (grid, below) = root.split_vertically(layout.grid_height);
        let rows = self.panels.len().div_ceil(self.columns).max(1);
        let cells = grid.split_evenly((rows, self.columns_used()));
        for (panel, cell) in self.panels.iter().zip(&cells) {
            draw_panel(cell, panel, layout, f).map_err(|e| fail(&e))?;
        }
        draw_legend(&below, layout).map_err(|e| fail(&e))?;
        root.present().map_err(|e| fail(&e))
    }
}

/// The SVG with its size in inches (the pixel grid kept as its viewBox) and its text in the
/// shipped font's family, falling back to any sans-serif.
fn physical_svg(svg: &str, w: u32, h: u32, opts: &RenderOptions) -> String {
    let (w_in, h_in) = (f64::from(w) / opts.dpi, f64::from(h) / opts.dpi);
    svg.replacen(
        &format!("<svg width=\"{w}\" height=\"{h}\""),
        &format!("<svg width=\"{w_in:.4}in\" height=\"{h_in:.4}in\""),
        1,
    )
    .replace(
        &format!("font-family=\"{FAMILY}\""),
        &format!("font-family=\"{SVG_FAMILY}\""),
    )
}

/// Colours for agents (colour-blind friendly "tab10" order).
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
const REFERENCE: RGBColor = PALETTE[REFERENCE_COLOR];
/// The energy band: a pale gold, a hue no agent is drawn in.
const BAND: RGBColor = RGBColor(240, 200, 60);
const BAND_ALPHA: f64 = 0.35;
const BOX: RGBColor = RGBColor(120, 120, 120);
const DIAGONAL: RGBColor = RGBColor(128, 128, 128);

fn drawable(v: f64, scale: Scale) -> bool {
    v.is_finite() && (scale == Scale::Linear || v > 0.0)
}

fn to_axis(v: f64, scale: Scale) -> f64 {
    match scale {
        Scale::Linear => v,
        Scale::Log => v.log10(),
    }
}

/// The (min, max) of drawable values, padded by 5 % (or widened when degenerate). A log
/// axis spanning more than a decade but holding fewer than three powers of ten is widened to
/// whole decades, so it is labelled by at least three of them.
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
    let (lo, hi) = (lo - 0.05 * span, hi + 0.05 * span);
    if scale == Scale::Log && hi - lo >= 1.0 {
        let decades = hi.floor() - lo.ceil() + 1.0;
        if decades < 3.0 {
            let (lo, hi) = (lo.floor(), hi.ceil());
            return if hi - lo < 2.0 {
                (lo, hi + 1.0)
            } else {
                (lo, hi)
            };
        }
    }
    (lo, hi)
}

/// Tick positions (in axis units), at most about `max_ticks` of them: "nice" 1-2-5 steps on
/// a linear axis; on a log axis powers of ten (every k-th when they are many), or 1-2-5
/// within the decade when the range spans less than one.
fn ticks(lo: f64, hi: f64, scale: Scale, max_ticks: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return vec![lo];
    }
    let max_ticks = max_ticks.max(2);
    let within = |v: &f64| *v >= lo - 1e-9 * (hi - lo) && *v <= hi + 1e-9 * (hi - lo);
    if scale == Scale::Log && hi - lo >= 1.0 {
        let step = ((hi - lo) / max_ticks as f64).ceil().max(1.0);
        let first = (lo / step).ceil() * step;
        return (0..)
            .map(|k| first + k as f64 * step)
            .take_while(|v| within(v))
            .collect();
    }
    if scale == Scale::Log {
        let out: Vec<f64> = (lo.floor() as i32..=hi.ceil() as i32)
            .flat_map(|d| [1.0, 2.0, 5.0].map(|m: f64| f64::from(d) + m.log10()))
            .filter(within)
            .collect();
        if out.len() >= 2 && out.len() <= max_ticks {
            return out;
        }
        // Less than a factor of 2 (or too many): linear ticks in the original units.
        return ticks(10f64.powf(lo), 10f64.powf(hi), Scale::Linear, max_ticks)
            .into_iter()
            .filter(|v| *v > 0.0)
            .map(f64::log10)
            .collect();
    }
    let raw = (hi - lo) / (max_ticks as f64 - 0.5).max(1.0);
    let magnitude = 10f64.powf(raw.log10().floor());
    // 1-2-5 steps from the first at or above `raw` down: a range that sits between two
    // multiples of that step still gets two ticks from a finer one.
    let steps = [10.0, 5.0, 2.0, 1.0, 0.5, 0.2, 0.1].map(|m| m * magnitude);
    let first_fit = steps.iter().rposition(|s| *s >= raw).unwrap_or(0);
    let along = |step: f64| -> Vec<f64> {
        let first = (lo / step).ceil() * step;
        (0..)
            .map(|k| first + k as f64 * step)
            .take_while(|v| within(v))
            // Snap values like 0.30000000000000004 and -0.0 for the labels.
            .map(|v| if v.abs() < 1e-12 * step { 0.0 } else { v })
            .collect()
    };
    let mut out = along(steps[first_fit]);
    for &step in &steps[first_fit + 1..] {
        if out.len() >= 2 {
            break;
        }
        out = along(step);
    }
    out
}

/// A linear f64 axis with our own tick positions ([`ticks`]); plotters' own f64 axis picks
/// evenly spaced ticks, which on a log-transformed axis fall between the decades.
struct Axis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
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

/// `10` with `k` in superscript digits: "10⁻³".
pub fn power_of_ten(k: i32) -> String {
    const DIGITS: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut s = String::from("10");
    if k < 0 {
        s.push('⁻');
    }
    for c in k.unsigned_abs().to_string().chars() {
        s.push(DIGITS[c.to_digit(10).unwrap_or(0) as usize]);
    }
    s
}

/// Tick label in the panel's original units; whole decades of a log axis as powers of ten.
fn tick_label(v: f64, scale: Scale) -> String {
    match scale {
        // A true minus sign, as in typeset text.
        Scale::Linear => compact_number(v).replacen('-', "−", 1),
        Scale::Log if (v - v.round()).abs() < 1e-9 => power_of_ten(v.round() as i32),
        Scale::Log => compact_number(10f64.powf(v)),
    }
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

/// A panel's axes: ranges, ticks and labels, fitted to the space the labels leave.
struct PanelAxes {
    x: Axis,
    y: Axis,
    x_labels: Vec<(f64, String)>,
    y_labels: Vec<(f64, String)>,
    x_desc: String,
    y_desc: String,
    y_area: u32,
    x_area: u32,
    /// Right margin: room for half the last x label.
    right: u32,
    /// Room above the plot for the title (or half the top y label).
    top: u32,
}

/// Tick labels; on a linear axis whose ticks reach 10⁴ or more, in units of a power of ten
/// (10³, 10⁶, …), returned for the axis description: "step (×10³)" over "0 20 40".
fn tick_labels(ticks: &[f64], scale: Scale) -> (Vec<(f64, String)>, Option<i32>) {
    let biggest = ticks.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let exponent = (scale == Scale::Linear && biggest >= 1e4)
        .then(|| (biggest.log10() / 3.0).floor() as i32 * 3);
    let unit = exponent.map_or(1.0, |k| 10f64.powi(k));
    let labels = ticks
        .iter()
        .map(|&v| (v, tick_label(v / unit, scale)))
        .collect();
    (labels, exponent)
}

fn with_unit(desc: &str, exponent: Option<i32>) -> String {
    match exponent {
        Some(k) => format!("{desc} (×{})", power_of_ten(k)),
        None => desc.to_string(),
    }
}

fn panel_axes(panel: &Panel, cell: (u32, u32), pt: f64, f: &FontRef<'_>) -> PanelAxes {
    let (xs, ys) = (panel.x_scale, panel.y_scale);
    let points = || panel.series.iter().flat_map(|s| s.points.iter());
    let box_x = panel.ref_boxes.iter().flat_map(|b| [b.x.0, b.x.1]);
    let (x0, x1) = if panel.x_tick_names.is_empty() {
        axis_range(points().map(|p| p.x).chain(box_x), xs)
    } else {
        let n = panel.x_tick_names.len() as f64;
        (-0.6, n - 0.4)
    };
    let band = panel
        .y_band
        .as_ref()
        .map(|b| [b.low, b.high])
        .unwrap_or([f64::NAN; 2]);
    let (y0, y1) = axis_range(
        points()
            .flat_map(|p| {
                let (l, h) = p.spread.unwrap_or((p.y, p.y));
                [p.y, l, h]
            })
            .chain(band)
            .chain(panel.ref_lines.iter().map(|r| r.y))
            .chain(panel.ref_boxes.iter().flat_map(|b| [b.y.0, b.y.1])),
        ys,
    );
    let em = TEXT_PT * pt;
    let label_w = |s: &str| text_width(f, s, em);
    // Tick marks 2 pt, labels 4 pt from the axis (plotters: twice the mark), 1 em high, a
    // gap, then the axis description.
    let x_area = (4.0 * pt + 2.2 * em).round() as u32;
    let top = if panel.title.is_empty() {
        0.7 * em
    } else {
        TITLE_PT * pt * 1.45
    };
    let plot_h = f64::from(cell.1) - f64::from(x_area) - top - 3.0 * pt;
    // Vertical ticks: about one per 2.5 lines of text.
    let y_max = ((plot_h / (2.5 * em)).floor() as usize).clamp(2, 6);
    let y_ticks = ticks(y0, y1, ys, y_max);
    let (y_labels, y_exp) = tick_labels(&y_ticks, ys);
    let widest = y_labels.iter().map(|(_, s)| label_w(s)).fold(0.0, f64::max);
    let y_area = (widest + 4.0 * pt + 1.6 * em).round() as u32;

    let fit_x = |labels: &[(f64, String)], right: f64| {
        let plot_w = f64::from(cell.0) - f64::from(y_area) - right - 2.0 * pt;
        let widest = labels.iter().map(|(_, s)| label_w(s)).fold(0.0, f64::max);
        (widest + 1.2 * em) * labels.len() as f64 <= plot_w
    };
    let (x_ticks, x_labels, x_exp) = if panel.x_tick_names.is_empty() {
        // As many ticks as fit with a gap of 1.2 em between neighbouring labels.
        let mut max = 6;
        loop {
            let t = ticks(x0, x1, xs, max);
            let (labels, exp) = tick_labels(&t, xs);
            let last = labels.last().map_or(0.0, |(_, s)| label_w(s));
            if max <= 2 || fit_x(&labels, last / 2.0) {
                break (t, labels, exp);
            }
            max -= 1;
        }
    } else {
        let names = &panel.x_tick_names;
        let widest = names.iter().map(|s| label_w(s)).fold(0.0, f64::max);
        let plot_w = f64::from(cell.0) - f64::from(y_area) - 8.0 * pt;
        let fit = ((plot_w / (widest + 0.8 * em)).floor() as usize).max(1);
        let stride = names.len().div_ceil(fit).max(1);
        let picked: Vec<(f64, String)> = names
            .iter()
            .enumerate()
            .step_by(stride)
            .map(|(k, s)| (k as f64, s.clone()))
            .collect();
        (picked.iter().map(|(v, _)| *v).collect(), picked, None)
    };
    // The last label is centred on its tick: leave room for its right half when the tick is
    // near the end of the axis.
    let last_w = x_labels.last().map_or(0.0, |(_, s)| label_w(s));
    let right = (last_w / 2.0 + 1.0 * pt).max(4.0 * pt);
    PanelAxes {
        x: Axis {
            lo: x0,
            hi: x1,
            ticks: x_ticks,
        },
        y: Axis {
            lo: y0,
            hi: y1,
            ticks: y_ticks,
        },
        x_labels,
        y_labels,
        x_desc: with_unit(&panel.x_label, x_exp),
        y_desc: with_unit(&panel.y_label, y_exp),
        y_area,
        x_area,
        right: right.round() as u32,
        top: top.round() as u32,
    }
}

fn label_of(labels: &[(f64, String)], v: f64) -> String {
    labels
        .iter()
        .find(|(t, _)| (t - v).abs() <= 1e-9 * (1.0 + v.abs()))
        .map(|(_, s)| s.clone())
        .unwrap_or_default()
}

/// Lengths given in points, as pixels of the figure being drawn.
#[derive(Debug, Clone, Copy)]
struct Pen {
    /// Pixels per point.
    pt: f64,
}

impl Pen {
    /// A margin, tick mark, marker radius or dash: at least one pixel, so it never vanishes.
    fn px(self, points: f64) -> u32 {
        (points * self.pt).round().max(1.0) as u32
    }

    /// A stroke width, at least one pixel.
    fn line(self, points: f64) -> u32 {
        (points * self.pt).max(1.0).round() as u32
    }

    fn font(self, points: f64) -> (&'static str, f64) {
        (FAMILY, style_size(points, self.pt))
    }
}

/// A panel's plot area, in axis units (log10 of the values on a logarithmic axis).
type PanelChart<'a, DB> = ChartContext<'a, DB, Cartesian2d<Axis, Axis>>;
/// What drawing on a panel returns: the backend's error, if any.
type Drawn<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// One panel, back to front: title, axes and grid, the shaded and outlined references, the
/// series, then the reference lines.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    layout: &Layout,
    f: &FontRef<'_>,
) -> Drawn<DB> {
    let pen = Pen { pt: layout.pt };
    let axes = panel_axes(panel, layout.cell, layout.pt, f);
    if !panel.title.is_empty() {
        draw_title(area, &panel.title, &axes, pen)?;
    }
    let mut chart = chart_with_grid(area, axes, pen)?;
    draw_references(&mut chart, panel, pen)?;
    for s in &panel.series {
        plot_series(&mut chart, s, (panel.x_scale, panel.y_scale), pen)?;
    }
    // Reference lines last: they stay visible where a curve converges onto them.
    draw_ref_lines(&mut chart, &panel.ref_lines, panel.y_scale, pen)
}

/// The title, centred over the plot, not the cell (the y labels take the cell's left part).
fn draw_title<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    axes: &PanelAxes,
    pen: Pen,
) -> Drawn<DB> {
    let centre = (axes.y_area as i32 + area.dim_in_pixel().0 as i32 - axes.right as i32) / 2;
    area.draw(&Text::new(
        title.to_string(),
        (centre, (0.15 * TITLE_PT * pen.pt).round() as i32),
        TextStyle::from(pen.font(TITLE_PT)).pos(Pos::new(HPos::Center, VPos::Top)),
    ))
}

/// The plot area inside the margins [`panel_axes`] fitted, with its axes, tick labels,
/// descriptions and grid drawn.
fn chart_with_grid<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    axes: PanelAxes,
    pen: Pen,
) -> Result<PanelChart<'a, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    let mut chart = ChartBuilder::on(area)
        .margin_top(axes.top)
        .margin_left(pen.px(1.0))
        .margin_right(axes.right)
        .margin_bottom(pen.px(3.0))
        .x_label_area_size(axes.x_area)
        .y_label_area_size(axes.y_area)
        .build_cartesian_2d(axes.x, axes.y)?;
    let x_fmt = |v: &f64| label_of(&axes.x_labels, *v);
    let y_fmt = |v: &f64| label_of(&axes.y_labels, *v);
    chart
        .configure_mesh()
        .x_desc(&axes.x_desc)
        .y_desc(&axes.y_desc)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style(pen.font(TEXT_PT))
        .axis_desc_style(pen.font(TEXT_PT))
        .set_all_tick_mark_size(pen.px(2.0))
        .axis_style(BLACK.stroke_width(pen.line(0.6)))
        .bold_line_style(RGBColor(225, 225, 225).stroke_width(pen.line(0.4)))
        .draw()?;
    Ok(chart)
}

/// What the series are drawn over: the shaded band, the outlined boxes and the diagonal.
fn draw_references<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    panel: &Panel,
    pen: Pen,
) -> Drawn<DB> {
    let (xs, ys) = (panel.x_scale, panel.y_scale);
    // The axes' ends, as panel_axes fitted them.
    let (x, y) = (chart.x_range(), chart.y_range());
    if let Some(b) = &panel.y_band {
        let (lo, hi) = (to_axis(b.low, ys), to_axis(b.high, ys));
        if lo.is_finite() && hi.is_finite() {
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x.start, lo), (x.end, hi)],
                BAND.mix(BAND_ALPHA).filled(),
            )))?;
        }
    }
    for b in &panel.ref_boxes {
        let (xa, xb) = (to_axis(b.x.0, xs), to_axis(b.x.1, xs));
        let (ya, yb) = (to_axis(b.y.0, ys), to_axis(b.y.1, ys));
        if [xa, xb, ya, yb].iter().all(|v| v.is_finite()) {
            chart.draw_series(std::iter::once(Rectangle::new(
                [(xa, ya), (xb, yb)],
                BOX.stroke_width(pen.line(0.8)),
            )))?;
        }
    }
    if panel.diagonal.is_some() {
        let (lo, hi) = (x.start.max(y.start), x.end.min(y.end));
        if lo < hi {
            chart.draw_series(LineSeries::new(
                [(lo, lo), (hi, hi)],
                DIAGONAL.stroke_width(pen.line(0.6)),
            ))?;
        }
    }
    Ok(())
}

/// The series' points that can be drawn on these scales, in axis units; a spread that
/// cannot is dropped, its point kept.
fn axis_points(s: &Series, (xs, ys): (Scale, Scale)) -> Vec<Point> {
    s.points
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
        .collect()
}

/// One series in its style and palette colour.
fn plot_series<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    s: &Series,
    scales: (Scale, Scale),
    pen: Pen,
) -> Drawn<DB> {
    let pts = axis_points(s, scales);
    if pts.is_empty() {
        return Ok(());
    }
    let color = PALETTE[s.color % PALETTE.len()];
    // A line through one point draws nothing: show it as a marker instead.
    let style = match s.style {
        Style::Line if pts.len() < 2 => Style::Markers,
        other => other,
    };
    match style {
        Style::Line => draw_curve(chart, &pts, color, pen),
        Style::Markers => {
            draw_error_bars(chart, &pts, color, pen)?;
            draw_dots(chart, &pts, color, pen)
        }
        Style::OpenMarkers => {
            draw_error_bars(chart, &pts, color, pen)?;
            chart.draw_series(pts.iter().map(|p| {
                Circle::new((p.x, p.y), pen.px(3.2), color.stroke_width(pen.line(0.8)))
            }))?;
            Ok(())
        }
        Style::Front => draw_front(chart, &pts, color, pen),
    }
}

/// A line through the points, over the band of their spreads when every point has one.
fn draw_curve<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    pts: &[Point],
    color: RGBColor,
    pen: Pen,
) -> Drawn<DB> {
    if pts.iter().all(|p| p.spread.is_some()) {
        // Along the tops, then back along the bottoms.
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
        color.stroke_width(pen.line(1.1)),
    ))?;
    Ok(())
}

/// Vertical bars over the points' spreads, drawn under their markers.
fn draw_error_bars<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    pts: &[Point],
    color: RGBColor,
    pen: Pen,
) -> Drawn<DB> {
    let style = color.stroke_width(pen.line(0.6));
    chart.draw_series(pts.iter().filter_map(|p| {
        p.spread
            .map(|(l, h)| PathElement::new(vec![(p.x, l), (p.x, h)], style))
    }))?;
    Ok(())
}

/// Filled markers at the points.
fn draw_dots<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    pts: &[Point],
    color: RGBColor,
    pen: Pen,
) -> Drawn<DB> {
    chart.draw_series(
        pts.iter()
            .map(|p| Circle::new((p.x, p.y), pen.px(1.8), color.filled())),
    )?;
    Ok(())
}

/// A Pareto front as a staircase in x order (both objectives minimised), with its points.
fn draw_front<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    pts: &[Point],
    color: RGBColor,
    pen: Pen,
) -> Drawn<DB> {
    let mut sorted = pts.to_vec();
    sorted.sort_by(|a, b| a.x.total_cmp(&b.x));
    let mut stairs = Vec::with_capacity(2 * sorted.len());
    for (k, p) in sorted.iter().enumerate() {
        if k > 0 {
            stairs.push((p.x, sorted[k - 1].y));
        }
        stairs.push((p.x, p.y));
    }
    chart.draw_series(LineSeries::new(stairs, color.stroke_width(pen.line(1.0))))?;
    draw_dots(chart, &sorted, color, pen)
}

/// The dashed horizontal reference lines across the whole x axis.
fn draw_ref_lines<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    lines: &[RefLine],
    ys: Scale,
    pen: Pen,
) -> Drawn<DB> {
    let x = chart.x_range();
    for r in lines {
        let y = to_axis(r.y, ys);
        if y.is_finite() {
            chart.draw_series(DashedLineSeries::new(
                [(x.start, y), (x.end, y)],
                pen.px(3.0),
                pen.px(2.0),
                REFERENCE.stroke_width(pen.line(0.8)),
            ))?;
        }
    }
    Ok(())
}

/// The legend rows and the note under the panels.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    layout: &Layout,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let pt = layout.pt;
    let px = |points: f64| (points * pt).round() as i32;
    let stroke = |points: f64| (points * pt).max(1.0).round() as u32;
    let style =
        TextStyle::from((FAMILY, style_size(TEXT_PT, pt))).pos(Pos::new(HPos::Left, VPos::Center));
    let line_h = 11.0 * pt;
    let (left, swatch_w, gap, spacing) = (4.0 * pt, 14.0 * pt, 3.0 * pt, 9.0 * pt);
    let mut y = 2.0 * pt + line_h / 2.0;
    for row in &layout.legend {
        let mut x = left;
        for (swatch, label, w) in row {
            let (sx, sy, sw) = (x.round() as i32, y.round() as i32, swatch_w.round() as i32);
            let mid = sx + sw / 2;
            match *swatch {
                Swatch::Line(c, banded) => {
                    if banded {
                        area.draw(&Rectangle::new(
                            [(sx, sy - px(2.5)), (sx + sw, sy + px(2.5))],
                            c.mix(0.18).filled(),
                        ))?;
                    }
                    area.draw(&PathElement::new(
                        vec![(sx, sy), (sx + sw, sy)],
                        c.stroke_width(stroke(1.1)),
                    ))?;
                }
                Swatch::Markers(c) => {
                    area.draw(&Circle::new((mid, sy), stroke(1.8), c.filled()))?;
                }
                Swatch::OpenMarkers(c) => {
                    area.draw(&Circle::new(
                        (mid, sy),
                        stroke(3.2),
                        c.stroke_width(stroke(0.8)),
                    ))?;
                }
                Swatch::Front(c) => {
                    area.draw(&PathElement::new(
                        vec![
                            (sx, sy + px(2.0)),
                            (mid, sy + px(2.0)),
                            (mid, sy - px(2.0)),
                            (sx + sw, sy - px(2.0)),
                        ],
                        c.stroke_width(stroke(1.0)),
                    ))?;
                    area.draw(&Circle::new((mid, sy + px(2.0)), stroke(1.8), c.filled()))?;
                }
                Swatch::Dashed(c) => {
                    for k in 0..3 {
                        let a = sx + k * px(5.5);
                        area.draw(&PathElement::new(
                            vec![(a, sy), ((a + px(3.0)).min(sx + sw), sy)],
                            c.stroke_width(stroke(0.8)),
                        ))?;
                    }
                }
                Swatch::Fill(c) => {
                    area.draw(&Rectangle::new(
                        [(sx, sy - px(3.5)), (sx + sw, sy + px(3.5))],
                        c.mix(BAND_ALPHA).filled(),
                    ))?;
                }
                Swatch::Outline(c) => {
                    area.draw(&Rectangle::new(
                        [(sx, sy - px(3.5)), (sx + sw, sy + px(3.5))],
                        c.stroke_width(stroke(0.8)),
                    ))?;
                }
            }
            area.draw(&Text::new(
                label.clone(),
                ((x + swatch_w + gap).round() as i32, sy),
                style.clone(),
            ))?;
            x += w + spacing;
        }
        y += line_h;
    }
    for line in &layout.note_lines {
        area.draw(&Text::new(
            line.clone(),
            (left.round() as i32, y.round() as i32),
            style.clone(),
        ))?;
        y += line_h;
    }
    Ok(())
}

fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8], dpi: f64) -> Result<(), PlotError> {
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
    // The pHYs chunk: programs that place the PNG (LaTeX, word processors) size it from this.
    let per_metre = (dpi / 0.0254).round() as u32;
    encoder.set_pixel_dims(Some(png::PixelDimensions {
        xppu: per_metre,
        yppu: per_metre,
        unit: png::Unit::Meter,
    }));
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
    fn powers_of_ten_are_written_with_superscripts() {
        assert_eq!(power_of_ten(-3), "10⁻³");
        assert_eq!(power_of_ten(0), "10⁰");
        assert_eq!(power_of_ten(12), "10¹²");
        assert_eq!(tick_label(-2.0, Scale::Log), "10⁻²");
        assert_eq!(tick_label(2f64.log10(), Scale::Log), "2");
        assert_eq!(tick_label(-0.5, Scale::Linear), "−0.5");
        // Every character of the labels is in the shipped font.
        let f = font().unwrap();
        for c in "⁰¹²³⁴⁵⁶⁷⁸⁹⁻−±–δ".chars() {
            assert_ne!(f.glyph_id(c).0, 0, "{c:?} is not in the font");
        }
    }

    #[test]
    fn ticks_are_round_numbers_inside_the_range() {
        // Span 1.86 and up to 5 ticks: the 1-2-5 step at or above 1.86 / 4.5 is 0.5.
        let t = ticks(0.07, 1.93, Scale::Linear, 5);
        assert_eq!(t, [0.5, 1.0, 1.5]);
        let t = ticks(20.4, 22.9, Scale::Linear, 6);
        assert_eq!(t.len(), 5, "{t:?}");
        for (k, v) in t.iter().enumerate() {
            assert!((v - (20.5 + 0.5 * k as f64)).abs() < 1e-12, "{t:?}");
        }
        // Fewer allowed: a coarser step.
        assert_eq!(
            ticks(0.0, 50000.0, Scale::Linear, 3),
            [0.0, 20000.0, 40000.0]
        );
        // A range between two multiples of the step (here 2): a finer step gives two ticks.
        assert_eq!(ticks(2.8, 4.9, Scale::Linear, 2), [3.0, 4.0]);
        let t = ticks(-3.0, 3.0, Scale::Linear, 5);
        assert!(
            t.contains(&0.0) && t.iter().all(|v| (-3.0..=3.0).contains(v)),
            "{t:?}"
        );
        // Log axis over five decades: the decades; over twelve with room for six: every other.
        assert_eq!(
            ticks(-3.2, 1.5, Scale::Log, 6),
            [-3.0, -2.0, -1.0, 0.0, 1.0]
        );
        assert_eq!(ticks(-10.5, 1.5, Scale::Log, 6).len(), 6);
        // Under one decade: 1, 2, 5 times the decades (0.2, 0.5, 1 here).
        let t: Vec<f64> = ticks(-0.8, 0.1, Scale::Log, 6)
            .iter()
            .map(|v| (10f64.powf(*v) * 1e6).round() / 1e6)
            .collect();
        assert_eq!(t, [0.2, 0.5, 1.0]);
        // A narrow log range still gets at least two ticks.
        assert!(ticks(1.30, 1.45, Scale::Log, 6).len() >= 2);
    }

    #[test]
    fn ranges_pad_and_ignore_undrawable_values() {
        let (lo, hi) = axis_range([1.0, 3.0, f64::NAN].into_iter(), Scale::Linear);
        assert!((lo - 0.9).abs() < 1e-12 && (hi - 3.1).abs() < 1e-12);
        // Log scale: non-positive values cannot be drawn; the range is in decades, and one
        // holding fewer than three powers of ten is widened to whole decades.
        let (lo, hi) = axis_range([0.0, 0.01, 1.0].into_iter(), Scale::Log);
        assert!((lo - (-2.1)).abs() < 1e-12 && (hi - 0.1).abs() < 1e-12);
        // The local-accuracy study's δ, 0.05 to 5: 10⁻² to 10¹, four labelled decades.
        assert_eq!(axis_range([0.05, 5.0].into_iter(), Scale::Log), (-2.0, 1.0));
        assert_eq!(ticks(-2.0, 1.0, Scale::Log, 6).len(), 4);
        // Nothing drawable: a unit range; a single value: widened around it.
        assert_eq!(
            axis_range([f64::NAN].into_iter(), Scale::Linear),
            (0.0, 1.0)
        );
        let (lo, hi) = axis_range([20.0].into_iter(), Scale::Linear);
        assert!(lo < 20.0 && hi > 20.0);
    }

    /// Columns of ink in a band of rows of an RGB image: the x positions with a dark pixel.
    fn ink_columns(buf: &[u8], w: usize, rows: std::ops::Range<usize>) -> Vec<bool> {
        (0..w)
            .map(|x| {
                rows.clone().any(|y| {
                    buf[3 * (y * w + x)..3 * (y * w + x) + 3]
                        .iter()
                        .all(|&c| c < 128)
                })
            })
            .collect()
    }

    #[test]
    fn png_text_has_even_letter_spacing() {
        // "llllllllll" drawn in the legend: the gaps between the strokes are equal to within
        // a pixel, as the font's equal advances make them (plotters' own text path truncates
        // every pen position and drops side bearings).
        let panel = Panel {
            series: vec![Series {
                label: "llllllllll".into(),
                points: vec![Point::new(0.0, 0.0), Point::new(1.0, 1.0)],
                ..Series::default()
            }],
            ..Panel::default()
        };
        let fig = Figure::new("", vec![panel], 1);
        let dir = tempfile::tempdir().unwrap();
        let opts = RenderOptions::default();
        let [_, png] = fig.write(dir.path(), "l", &opts).unwrap();
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        let (w, h) = (info.width as usize, info.height as usize);
        let layout = fig.layout(&opts, font().unwrap());
        let legend_row = layout.grid_height as usize..h;
        let ink = ink_columns(&buf, w, legend_row);
        // Skip the swatch: strokes start after its 14 pt + 3 pt gap.
        let start = (21.0 * opts.px_per_pt()) as usize;
        let mut strokes = Vec::new();
        for x in start..w {
            if ink[x] && !ink[x - 1] {
                strokes.push(x);
            }
        }
        assert_eq!(strokes.len(), 10, "{strokes:?}");
        let gaps: Vec<usize> = strokes.windows(2).map(|p| p[1] - p[0]).collect();
        let (lo, hi) = (gaps.iter().min().unwrap(), gaps.iter().max().unwrap());
        assert!(hi - lo <= 1, "uneven glyph spacing {gaps:?}");
    }

    #[test]
    fn figure_writes_svg_and_a_decodable_png_at_the_asked_size() {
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
                y_band: Some(Band {
                    label: "band".into(),
                    low: 0.2,
                    high: 0.4,
                }),
                ref_lines: vec![RefLine {
                    label: "optimum".into(),
                    y: 0.1,
                }],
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
                diagonal: Some("y = x".into()),
                ..Panel::default()
            },
        ];
        let fig = Figure::new("test figure", panels, 2).with_note("n = 2 trials");
        let opts = RenderOptions {
            width_in: 7.0,
            dpi: 150.0,
        };
        let [svg, png] = fig.write(dir.path(), "fig", &opts).unwrap();
        let svg_text = std::fs::read_to_string(svg).unwrap();
        assert!(
            svg_text.starts_with("<svg width=\"7.0000in\""),
            "{}",
            &svg_text[..80]
        );
        for label in ["LC-TD3", "optimum", "band", "y = x", "n = 2 trials"] {
            assert!(svg_text.contains(label), "{label}");
        }
        // The title is the page's caption, not drawn.
        assert!(!svg_text.contains("test figure"));
        // Decode the PNG: the right size, and not a blank page (some non-white pixels).
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), fig.size(&opts).unwrap());
        assert_eq!(info.width, 1050);
        let dark = buf[..info.buffer_size()]
            .chunks(3)
            .filter(|p| p.iter().all(|&c| c < 100))
            .count();
        assert!(dark > 500, "only {dark} dark pixels");
    }

    #[test]
    fn sizes_out_of_range_are_refused_by_name() {
        let bad = RenderOptions {
            width_in: 0.5,
            dpi: 300.0,
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("--figure-width-in")
        );
        let bad = RenderOptions {
            width_in: 3.5,
            dpi: f64::NAN,
        };
        assert!(bad.validate().unwrap_err().to_string().contains("--dpi"));
    }
}
