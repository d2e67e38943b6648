//! Progress chart: panels of metric series over session dates, as one SVG (DESIGN.md section 6).
//!
//! Written directly as SVG rather than with `plotters`: the layout rules below need every text
//! measured and placed by the layout itself (legends outside the plot area, labels that never
//! overlap or leave their panel, one font family) and each panel as a `<g class="panel">`
//! with its bounding `<rect>`; plotters draws legends inside the plot area, writes its own font
//! list and has no groups.
//!
//! Layout rules (any request):
//! * A chart is a title (above every panel) and panels: full-width panels stacked, and small
//!   multiples packed in rows of up to three (one column per 230 px of width).
//! * A line panel holds at most [`MAX_SERIES_PER_PANEL`] series (the caller splits more over
//!   more panels); a range panel holds one group of min-max bars per joint.
//! * Bands: one per reference, drawn once behind the data, listed once in the legend.
//! * Legends sit outside the plot area: in a column on the right when the panel is at least
//!   [`LEGEND_RIGHT_MIN_WIDTH`] px wide, else in rows under the x axis.
//! * Every axis says its unit; the time axis shows session dates (day and month; the years are
//!   in the chart title), thinned so no two overlap.
//! * Text is at least 9 px; every text is cut (with "…") to the room it has, so nothing leaves
//!   its panel at any width from [`MIN_SIZE`] px; the layout is designed for 480 px and wider.
//! * The height is what the panels need; a larger requested height stretches the plots.

use super::svg::{Anchor, Svg, text_width};

/// Smallest accepted width or height, pixels.
pub const MIN_SIZE: u32 = 200;
/// Largest accepted width or height, pixels.
pub const MAX_SIZE: u32 = 4000;
/// Width the API uses when a request leaves it 0; a height of 0 is what the panels need.
pub const DEFAULT_WIDTH: u32 = 800;
/// Series one line panel draws at most.
pub const MAX_SERIES_PER_PANEL: usize = 6;
/// A panel at least this wide has its legend on the right of the plot, else under it.
pub const LEGEND_RIGHT_MIN_WIDTH: f64 = 520.0;

/// Font sizes, px.
const TITLE_PX: f64 = 14.0;
const PANEL_TITLE_PX: f64 = 11.0;
const TEXT_PX: f64 = 10.0;
const TICK_PX: f64 = 9.0;
/// Padding inside a panel, and gap between panels.
const PAD: f64 = 6.0;
const GAP: f64 = 8.0;
/// Line height of a legend entry.
const LEGEND_ROW: f64 = 13.0;
const MIN_PLOT_H: f64 = 70.0;
const SMALL_MULTIPLE_MIN_W: f64 = 230.0;
const SECONDS_PER_DAY: f64 = 86_400.0;
/// DejaVu Sans Bold is up to 15 % wider than the book weight.
const BOLD_WIDTH: f64 = 1.15;

/// Series colours (Tableau 10), cycled within a panel.
pub const COLORS: [&str; 10] = [
    "#4e79a7", "#f28e2b", "#e15759", "#59a14f", "#b07aa1", "#76b7b2", "#9c755f", "#ff9da7", "#bab0ac", "#edc948",
];
const AXIS: &str = "#555555";
const GRID: &str = "#e4e4e4";
const INK: &str = "#222222";
const MUTED: &str = "#666666";

/// Why a chart could not be drawn.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChartError {
    /// Width or height outside `MIN_SIZE..=MAX_SIZE` (a height of 0 means "as needed").
    #[error("{dimension} {value} px is outside {MIN_SIZE}..={MAX_SIZE}")]
    BadSize { dimension: &'static str, value: u32 },
}

/// A reference band, in the panel's unit. Infinite ends reach the edge of the axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub lo: f64,
    pub hi: f64,
    /// Legend text, e.g. "good 75–100 %".
    pub label: String,
    pub color: &'static str,
    pub opacity: f64,
}

/// One series of a line panel: (unix seconds, value in the panel's unit).
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// One joint of a range panel: per session (unix seconds, min, max) in the panel's unit.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeGroup {
    /// Short joint name, e.g. "PIP".
    pub label: String,
    pub bars: Vec<(f64, f64, f64)>,
    /// The group's reference band (index into [`Panel::bands`]).
    pub band: Option<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum PanelKind {
    Lines(Vec<Line>),
    Ranges(Vec<RangeGroup>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    /// One line under the title (e.g. what "better" means).
    pub note: Option<String>,
    /// The y axis' unit, e.g. "degrees", "% of normal".
    pub y_unit: String,
    pub kind: PanelKind,
    /// Distinct bands; a line panel draws each across the plot, a range panel behind the
    /// groups that name it.
    pub bands: Vec<Band>,
    /// Values the y axis shows even without data there (e.g. 0 and 100 %).
    pub y_include: Vec<f64>,
    /// Full width (stacked) or a small multiple.
    pub full_width: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub panels: Vec<Panel>,
}

/// A text drawn, with the box the layout reserved for it (for the layout's own checks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextBox {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
    /// Index of the panel it belongs to, `None` for the chart title.
    pub panel: Option<usize>,
}

/// What was drawn: the SVG, its height, the panel rectangles and the text boxes.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub svg: String,
    pub height: f64,
    pub panels: Vec<(f64, f64, f64, f64)>,
    pub texts: Vec<TextBox>,
}

/// Checks a requested size: width in range, height 0 (as needed) or in range.
pub fn check_size(width: u32, height: u32) -> Result<(), ChartError> {
    if !(MIN_SIZE..=MAX_SIZE).contains(&width) {
        return Err(ChartError::BadSize {
            dimension: "width",
            value: width,
        });
    }
    if height != 0 && !(MIN_SIZE..=MAX_SIZE).contains(&height) {
        return Err(ChartError::BadSize {
            dimension: "height",
            value: height,
        });
    }
    Ok(())
}

/// Renders `chart` `width` px wide; `height` 0 is what the panels need, a larger one stretches
/// the plots (a smaller one is exceeded: panels never shrink below their minimum).
pub fn render(chart: &Chart, width: u32, height: u32) -> Result<Rendered, ChartError> {
    check_size(width, height)?;
    let w = f64::from(width);
    let mut r = Renderer {
        svg: None,
        texts: Vec::new(),
        panel: None,
    };
    let layout = layout(chart, w, f64::from(height));
    let total_h = layout.height;
    r.svg = Some(Svg::new(w, total_h));
    let title = fit(&chart.title, TITLE_PX, (w - 2.0 * PAD) / BOLD_WIDTH);
    r.text(PAD, PAD + TITLE_PX, TITLE_PX, Anchor::Start, true, INK, &title);
    let domain = time_domain(chart);
    let mut rects = Vec::with_capacity(chart.panels.len());
    for (i, (panel, rect)) in chart.panels.iter().zip(&layout.rects).enumerate() {
        r.panel = Some(i);
        draw_panel(&mut r, panel, *rect, domain);
        rects.push(*rect);
    }
    if chart.panels.is_empty() {
        r.panel = None;
        r.text(
            w / 2.0,
            total_h / 2.0,
            TEXT_PX * 1.4,
            Anchor::Middle,
            false,
            MUTED,
            "no sessions",
        );
    }
    let svg = r.svg.take().map(Svg::finish).unwrap_or_default();
    Ok(Rendered {
        svg,
        height: total_h,
        panels: rects,
        texts: r.texts,
    })
}

struct Renderer {
    svg: Option<Svg>,
    texts: Vec<TextBox>,
    panel: Option<usize>,
}

impl Renderer {
    fn svg(&mut self) -> &mut Svg {
        self.svg.get_or_insert_with(|| Svg::new(0.0, 0.0))
    }

    #[allow(clippy::too_many_arguments)]
    fn text(&mut self, x: f64, y: f64, size: f64, anchor: Anchor, bold: bool, fill: &str, s: &str) {
        if s.is_empty() {
            return;
        }
        let w = text_width(s, size) * if bold { BOLD_WIDTH } else { 1.0 };
        let x0 = match anchor {
            Anchor::Start => x,
            Anchor::Middle => x - w / 2.0,
            Anchor::End => x - w,
        };
        self.texts.push(TextBox {
            x0,
            y0: y - 0.96 * size,
            x1: x0 + w,
            y1: y + 0.24 * size,
            panel: self.panel,
        });
        self.svg().text(x, y, size, anchor, bold, fill, s);
    }
}

/// `s` cut to fit `max_w` at `size`, with "…" when cut.
pub fn fit(s: &str, size: f64, max_w: f64) -> String {
    if text_width(s, size) <= max_w {
        return s.to_owned();
    }
    let mut out = String::new();
    for c in s.chars() {
        let candidate = format!("{out}{c}…");
        if text_width(&candidate, size) > max_w {
            break;
        }
        out.push(c);
    }
    if out.is_empty() {
        String::new()
    } else {
        out.push('…');
        out
    }
}

struct Layout {
    height: f64,
    rects: Vec<(f64, f64, f64, f64)>,
}

/// Panel rectangles: full-width panels stacked, runs of small multiples in rows.
fn layout(chart: &Chart, w: f64, requested_h: f64) -> Layout {
    let top = PAD + TITLE_PX + 8.0;
    let cols = ((w / SMALL_MULTIPLE_MIN_W).floor() as usize).clamp(1, 3);
    // Rows: (panel indices, is a row of small multiples).
    let mut rows: Vec<Vec<usize>> = Vec::new();
    let mut i = 0;
    while i < chart.panels.len() {
        if chart.panels[i].full_width {
            rows.push(vec![i]);
            i += 1;
        } else {
            let mut row = Vec::new();
            while i < chart.panels.len() && !chart.panels[i].full_width && row.len() < cols {
                row.push(i);
                i += 1;
            }
            rows.push(row);
        }
    }
    let inner_w = w - 2.0 * PAD;
    let row_widths: Vec<f64> = rows
        .iter()
        .map(|row| {
            if chart.panels[row[0]].full_width {
                inner_w
            } else {
                (inner_w - GAP * (cols as f64 - 1.0)) / cols as f64
            }
        })
        .collect();
    let mut heights: Vec<f64> = rows
        .iter()
        .zip(&row_widths)
        .map(|(row, &pw)| {
            row.iter()
                .map(|&p| needed_height(&chart.panels[p], pw))
                .fold(0.0, f64::max)
        })
        .collect();
    let needed = top + heights.iter().sum::<f64>() + GAP * rows.len() as f64;
    if requested_h > needed && !rows.is_empty() {
        let extra = (requested_h - needed) / rows.len() as f64;
        for h in &mut heights {
            *h += extra;
        }
    }
    let mut rects = vec![(0.0, 0.0, 0.0, 0.0); chart.panels.len()];
    let mut y = top;
    for ((row, &pw), &h) in rows.iter().zip(&row_widths).zip(&heights) {
        for (k, &p) in row.iter().enumerate() {
            rects[p] = (PAD + k as f64 * (pw + GAP), y, pw, h);
        }
        y += h + GAP;
    }
    let height = if chart.panels.is_empty() {
        requested_h.max(120.0)
    } else {
        y.max(requested_h)
    };
    Layout { height, rects }
}

/// A legend entry.
#[derive(Debug, Clone)]
enum Entry<'a> {
    Line(&'a str, &'static str),
    Band(&'a Band),
    Bar(&'static str),
}

impl Entry<'_> {
    fn label(&self) -> &str {
        match self {
            Entry::Line(l, _) => l,
            Entry::Band(b) => &b.label,
            Entry::Bar(_) => "session min–max",
        }
    }

    fn width(&self) -> f64 {
        20.0 + text_width(self.label(), TEXT_PX)
    }
}

fn entries(panel: &Panel) -> Vec<Entry<'_>> {
    let mut out = Vec::new();
    match &panel.kind {
        PanelKind::Lines(lines) => {
            for (k, l) in lines.iter().enumerate() {
                out.push(Entry::Line(&l.label, COLORS[k % COLORS.len()]));
            }
        }
        PanelKind::Ranges(_) => out.push(Entry::Bar(COLORS[0])),
    }
    out.extend(panel.bands.iter().filter(|b| !b.label.is_empty()).map(Entry::Band));
    out
}

/// Header: title, note, unit line.
fn header_height(panel: &Panel) -> f64 {
    PAD + PANEL_TITLE_PX + if panel.note.is_some() { TEXT_PX + 3.0 } else { 0.0 } + TICK_PX + 4.0 + PLOT_BELOW_UNIT
}

/// Room between the unit line and the plot: the top tick label is centred on the plot's top.
const PLOT_BELOW_UNIT: f64 = 9.0;
/// Room between the plot and the first line under it: the bottom tick label is centred on it.
const PLOT_ABOVE_FOOTER: f64 = 7.0;

/// Under the plot: ticks and the axis caption (line panels) or group labels, bands and dates.
fn footer_height(panel: &Panel) -> f64 {
    match panel.kind {
        PanelKind::Lines(_) => PLOT_ABOVE_FOOTER + 2.0 * (TICK_PX + 3.0),
        PanelKind::Ranges(_) => PLOT_ABOVE_FOOTER + 3.0 * (TICK_PX + 3.0),
    }
}

struct LegendPlacement {
    right: bool,
    /// Width of the right column, or the rows under the plot.
    column_w: f64,
    rows: Vec<Vec<usize>>,
}

fn legend_placement(panel: &Panel, pw: f64) -> LegendPlacement {
    let entries = entries(panel);
    let inner = pw - 2.0 * PAD;
    if pw >= LEGEND_RIGHT_MIN_WIDTH {
        let widest = entries.iter().map(Entry::width).fold(0.0, f64::max);
        return LegendPlacement {
            right: true,
            column_w: widest.min(0.38 * inner) + 8.0,
            rows: (0..entries.len()).map(|k| vec![k]).collect(),
        };
    }
    // Rows under the plot, entries flowing left to right.
    let mut rows: Vec<Vec<usize>> = Vec::new();
    let mut used = f64::INFINITY;
    for (k, e) in entries.iter().enumerate() {
        let ew = e.width().min(inner) + 10.0;
        if used + ew > inner {
            rows.push(Vec::new());
            used = 0.0;
        }
        if let Some(row) = rows.last_mut() {
            row.push(k);
        }
        used += ew;
    }
    LegendPlacement {
        right: false,
        column_w: 0.0,
        rows,
    }
}

fn needed_height(panel: &Panel, pw: f64) -> f64 {
    let legend = legend_placement(panel, pw);
    let legend_h = legend.rows.len() as f64 * LEGEND_ROW;
    let (plot, below) = if legend.right {
        (MIN_PLOT_H.max(legend_h), 0.0)
    } else {
        (MIN_PLOT_H, legend_h + 2.0)
    };
    header_height(panel) + plot + footer_height(panel) + below + PAD
}

/// The first and last session time over every panel, padded; `None` without data.
fn time_domain(chart: &Chart) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in &chart.panels {
        match &p.kind {
            PanelKind::Lines(lines) => {
                for (t, _) in lines.iter().flat_map(|l| &l.points) {
                    lo = lo.min(*t);
                    hi = hi.max(*t);
                }
            }
            PanelKind::Ranges(groups) => {
                for (t, _, _) in groups.iter().flat_map(|g| &g.bars) {
                    lo = lo.min(*t);
                    hi = hi.max(*t);
                }
            }
        }
    }
    if !lo.is_finite() {
        return None;
    }
    let span = (hi - lo).max(SECONDS_PER_DAY);
    let pad = 0.04 * span;
    Some((lo - pad, hi + pad.max(if hi > lo { 0.0 } else { SECONDS_PER_DAY })))
}

/// Nice ticks covering `[lo, hi]`, at most `max_ticks`.
fn ticks(lo: f64, hi: f64, max_ticks: usize) -> (f64, f64, Vec<f64>) {
    let (lo, hi) = if hi > lo { (lo, hi) } else { (lo - 1.0, hi + 1.0) };
    let raw = (hi - lo) / (max_ticks.max(2) - 1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| (((hi / s).ceil() - (lo / s).floor()) as usize) < max_ticks.max(2))
        .unwrap_or(10.0 * mag);
    let a = (lo / step).floor() * step;
    let b = (hi / step).ceil() * step;
    let n = ((b - a) / step).round() as usize;
    let t = (0..=n).map(|k| a + k as f64 * step).collect();
    (a, b, t)
}

fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
            + usize::from((step * 10f64.powi(-step.log10().floor() as i32) - 2.5).abs() < 1e-9)
    };
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_owned()
    } else {
        s.replace('-', "−")
    }
}

/// Day and month of a unix time, e.g. "8 Jan" (UTC).
pub fn day_month(unix_s: f64) -> String {
    let (_, m, d) = civil(unix_s);
    const MONTHS: [&str; 12] = [
        "Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec",
    ];
    format!("{d} {}", MONTHS[(m - 1) as usize % 12])
}

/// "YYYY-MM-DD" of a unix time (UTC).
pub fn iso_date(unix_s: f64) -> String {
    let (y, m, d) = civil(unix_s);
    format!("{y:04}-{m:02}-{d:02}")
}

/// (year, month, day) of a unix time, UTC (Hinnant's algorithm).
fn civil(unix_s: f64) -> (i64, i64, i64) {
    let days = (unix_s / SECONDS_PER_DAY).floor() as i64 + 719_468;
    let era = days.div_euclid(146_097);
    let doe = days.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(month <= 2), month, day)
}

/// The y range of a panel's data, bands and includes.
fn y_extent(panel: &Panel) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut see = |v: f64| {
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    };
    match &panel.kind {
        PanelKind::Lines(lines) => lines.iter().flat_map(|l| &l.points).for_each(|p| see(p.1)),
        PanelKind::Ranges(groups) => groups.iter().flat_map(|g| &g.bars).for_each(|b| {
            see(b.1);
            see(b.2);
        }),
    }
    for b in &panel.bands {
        see(b.lo);
        see(b.hi);
    }
    panel.y_include.iter().for_each(|v| see(*v));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    // A few tenths below 0 (noise at rest) would add a whole tick step below the axis.
    if lo < 0.0 && -lo < 0.02 * (hi - lo) && panel.y_include.contains(&0.0) {
        lo = 0.0;
    }
    (lo, hi)
}

fn draw_panel(r: &mut Renderer, panel: &Panel, rect: (f64, f64, f64, f64), domain: Option<(f64, f64)>) {
    let (px, py, pw, ph) = rect;
    r.svg().open_group("panel", &panel.title);
    r.svg().rect("panel-frame", px, py, pw, ph, "none", 0.0, "#cccccc");
    let inner_w = pw - 2.0 * PAD;
    let mut y = py + PAD + PANEL_TITLE_PX;
    let title = fit(&panel.title, PANEL_TITLE_PX, inner_w / BOLD_WIDTH);
    r.text(px + PAD, y, PANEL_TITLE_PX, Anchor::Start, true, INK, &title);
    if let Some(note) = &panel.note {
        y += TEXT_PX + 3.0;
        let note = fit(note, TEXT_PX, inner_w);
        r.text(px + PAD, y, TEXT_PX, Anchor::Start, false, MUTED, &note);
    }
    let legend = legend_placement(panel, pw);
    let unit_y = y + TICK_PX + 4.0;
    let plot_top = unit_y + PLOT_BELOW_UNIT;
    let below_h = if legend.right {
        0.0
    } else {
        legend.rows.len() as f64 * LEGEND_ROW + 2.0
    };
    let plot_bottom = py + ph - PAD - below_h - footer_height(panel);

    // Y axis: ticks sized to the plot height, labels right-aligned left of the plot.
    let max_ticks = (((plot_bottom - plot_top) / 22.0).floor() as usize + 1).clamp(2, 8);
    let (lo, hi) = y_extent(panel);
    let (y0, y1, yticks) = ticks(lo, hi, max_ticks);
    let step = if yticks.len() > 1 { yticks[1] - yticks[0] } else { 1.0 };
    let labels: Vec<String> = yticks.iter().map(|v| tick_label(*v, step)).collect();
    let label_w = labels.iter().map(|l| text_width(l, TICK_PX)).fold(0.0, f64::max);
    let plot_left = px + PAD + label_w + 4.0;
    let plot_right = if legend.right {
        px + pw - PAD - legend.column_w
    } else {
        px + pw - PAD
    };
    let unit = fit(&panel.y_unit, TICK_PX, plot_right - px - PAD);
    r.text(px + PAD, unit_y, TICK_PX, Anchor::Start, false, MUTED, &unit);
    let sy = |v: f64| plot_bottom - (v - y0) / (y1 - y0) * (plot_bottom - plot_top);

    // Bands behind everything else.
    if let PanelKind::Lines(_) = panel.kind {
        for b in &panel.bands {
            let (a, c) = (b.lo.max(y0), b.hi.min(y1));
            if c > a {
                r.svg().rect(
                    "band",
                    plot_left,
                    sy(c),
                    plot_right - plot_left,
                    sy(a) - sy(c),
                    b.color,
                    b.opacity,
                    "none",
                );
            }
        }
    }
    for (v, l) in yticks.iter().zip(&labels) {
        let yy = sy(*v);
        r.svg().line(plot_left, yy, plot_right, yy, GRID, 1.0);
        r.text(
            plot_left - 4.0,
            yy + 0.35 * TICK_PX,
            TICK_PX,
            Anchor::End,
            false,
            AXIS,
            l,
        );
    }
    r.svg().rect(
        "plot",
        plot_left,
        plot_top,
        plot_right - plot_left,
        plot_bottom - plot_top,
        "none",
        0.0,
        AXIS,
    );

    match &panel.kind {
        PanelKind::Lines(lines) => {
            draw_lines(r, lines, (plot_left, plot_right, plot_bottom), domain, &sy);
            draw_date_axis(r, lines, (px, pw, plot_left, plot_right, plot_bottom), domain);
        }
        PanelKind::Ranges(groups) => {
            draw_ranges(r, panel, groups, (plot_left, plot_right, plot_bottom), domain, &sy);
        }
    }
    let has_data = match &panel.kind {
        PanelKind::Lines(lines) => lines.iter().any(|l| !l.points.is_empty()),
        PanelKind::Ranges(groups) => groups.iter().any(|g| !g.bars.is_empty()),
    };
    if !has_data {
        let cy = (plot_top + plot_bottom) / 2.0;
        r.text(
            (plot_left + plot_right) / 2.0,
            cy,
            TEXT_PX,
            Anchor::Middle,
            false,
            MUTED,
            "no sessions",
        );
    }
    draw_legend(
        r,
        panel,
        &legend,
        (px, pw, plot_top, plot_right, py + ph - PAD - below_h + 2.0),
    );
    r.svg().close_group();
}

fn x_of(t: f64, domain: Option<(f64, f64)>, left: f64, right: f64) -> f64 {
    match domain {
        Some((a, b)) if b > a => left + (t - a) / (b - a) * (right - left),
        _ => (left + right) / 2.0,
    }
}

fn draw_lines(
    r: &mut Renderer,
    lines: &[Line],
    (left, right, _bottom): (f64, f64, f64),
    domain: Option<(f64, f64)>,
    sy: &dyn Fn(f64) -> f64,
) {
    for (k, l) in lines.iter().enumerate() {
        let color = COLORS[k % COLORS.len()];
        let pts: Vec<(f64, f64)> = l
            .points
            .iter()
            .map(|&(t, v)| (x_of(t, domain, left, right), sy(v)))
            .collect();
        r.svg().polyline(&pts, color, 1.8);
        for (x, y) in pts {
            r.svg().circle(x, y, 2.4, color);
        }
    }
}

/// Session dates under a line panel, thinned left to right (the last one kept), and the caption.
fn draw_date_axis(
    r: &mut Renderer,
    lines: &[Line],
    (px, pw, left, right, bottom): (f64, f64, f64, f64, f64),
    domain: Option<(f64, f64)>,
) {
    let mut days: Vec<f64> = lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| (p.0 / SECONDS_PER_DAY).floor()))
        .collect();
    days.sort_by(f64::total_cmp);
    days.dedup();
    // (x of the tick, first session time of that day, label, width)
    let ticks: Vec<(f64, String, f64)> = days
        .iter()
        .map(|d| {
            let t = lines
                .iter()
                .flat_map(|l| l.points.iter().map(|p| p.0))
                .filter(|t| (t / SECONDS_PER_DAY).floor() == *d)
                .fold(f64::INFINITY, f64::min);
            let label = day_month(t);
            let w = text_width(&label, TICK_PX);
            (x_of(t, domain, left, right), label, w)
        })
        .collect();
    let (min_x, max_x) = (px + PAD, px + pw - PAD);
    let fits = |x: f64, w: f64| x - w / 2.0 >= min_x && x + w / 2.0 <= max_x;
    let mut chosen: Vec<usize> = Vec::new();
    for (k, (x, _, w)) in ticks.iter().enumerate() {
        if !fits(*x, *w) {
            continue;
        }
        let clear = chosen
            .last()
            .is_none_or(|&j| ticks[j].0 + ticks[j].2 / 2.0 + 6.0 <= x - w / 2.0);
        if clear {
            chosen.push(k);
        }
    }
    // Keep the last session's date: drop the chosen ones it would touch.
    if let Some(last) = ticks.len().checked_sub(1)
        && !chosen.contains(&last)
        && fits(ticks[last].0, ticks[last].2)
    {
        let left_edge = ticks[last].0 - ticks[last].2 / 2.0;
        chosen.retain(|&j| ticks[j].0 + ticks[j].2 / 2.0 + 6.0 <= left_edge);
        chosen.push(last);
    }
    for (x, _, _) in &ticks {
        r.svg().line(*x, bottom, *x, bottom + 3.0, AXIS, 1.0);
    }
    let y = bottom + PLOT_ABOVE_FOOTER + TICK_PX;
    for &k in &chosen {
        let (x, label, _) = &ticks[k];
        r.text(*x, y, TICK_PX, Anchor::Middle, false, AXIS, label);
    }
    let caption = fit("session date", TICK_PX, right - left);
    r.text(
        (left + right) / 2.0,
        y + TICK_PX + 3.0,
        TICK_PX,
        Anchor::Middle,
        false,
        MUTED,
        &caption,
    );
}

fn draw_ranges(
    r: &mut Renderer,
    panel: &Panel,
    groups: &[RangeGroup],
    (left, right, bottom): (f64, f64, f64),
    domain: Option<(f64, f64)>,
    sy: &dyn Fn(f64) -> f64,
) {
    if groups.is_empty() {
        return;
    }
    let n = groups.len() as f64;
    let gap = 6.0;
    let gw = ((right - left) - gap * (n + 1.0)) / n;
    for (k, g) in groups.iter().enumerate() {
        let gl = left + gap + k as f64 * (gw + gap);
        let gr = gl + gw;
        let band = g.band.and_then(|b| panel.bands.get(b));
        if let Some(b) = band {
            let (top, bot) = (sy(b.hi), sy(b.lo));
            r.svg().rect("band", gl, top, gw, bot - top, b.color, b.opacity, "none");
        }
        let bar_w = (gw / (g.bars.len().max(1) as f64) * 0.6).clamp(1.0, 4.0);
        for &(t, lo, hi) in &g.bars {
            let x = x_of(t, domain, gl + bar_w, gr - bar_w);
            let (a, b) = (sy(hi), sy(lo));
            r.svg().line(x, a, x, b.max(a + 1.0), COLORS[0], bar_w);
        }
        // Joint name, its band, and the first / last session dates under the group.
        let mid = (gl + gr) / 2.0;
        let y1 = bottom + PLOT_ABOVE_FOOTER + TICK_PX;
        let label = fit(&g.label, TICK_PX, gw / BOLD_WIDTH);
        r.text(mid, y1, TICK_PX, Anchor::Middle, true, INK, &label);
        if let Some(b) = band {
            let s = fit(&band_numbers(b), TICK_PX, gw);
            r.text(mid, y1 + TICK_PX + 3.0, TICK_PX, Anchor::Middle, false, MUTED, &s);
        }
        if let (Some(first), Some(last)) = (g.bars.first(), g.bars.last()) {
            let (a, b) = (day_month(first.0), day_month(last.0));
            let y3 = y1 + 2.0 * (TICK_PX + 3.0);
            if first.0 == last.0 || text_width(&a, TICK_PX) + text_width(&b, TICK_PX) + 6.0 > gw {
                if text_width(&b, TICK_PX) <= gw {
                    r.text(mid, y3, TICK_PX, Anchor::Middle, false, AXIS, &b);
                }
            } else {
                r.text(gl, y3, TICK_PX, Anchor::Start, false, AXIS, &a);
                r.text(gr, y3, TICK_PX, Anchor::End, false, AXIS, &b);
            }
        }
    }
}

/// "−30 to 90" of a band, in its unit's numbers.
fn band_numbers(b: &Band) -> String {
    let f = |v: f64| tick_label(v.round(), 1.0);
    format!("{} to {}", f(b.lo), f(b.hi))
}

fn draw_legend(
    r: &mut Renderer,
    panel: &Panel,
    legend: &LegendPlacement,
    (px, pw, plot_top, plot_right, below_top): (f64, f64, f64, f64, f64),
) {
    let entries = entries(panel);
    let inner = pw - 2.0 * PAD;
    let (x0, y0) = if legend.right {
        (plot_right + 8.0, plot_top)
    } else {
        (px + PAD, below_top)
    };
    for (row_k, row) in legend.rows.iter().enumerate() {
        let y = y0 + row_k as f64 * LEGEND_ROW;
        let mut x = x0;
        for &k in row {
            let e = &entries[k];
            let cy = y + LEGEND_ROW / 2.0;
            match e {
                Entry::Line(_, color) => {
                    r.svg().line(x, cy, x + 14.0, cy, color, 1.8);
                    r.svg().circle(x + 7.0, cy, 2.4, color);
                }
                Entry::Band(b) => r.svg().rect(
                    "legend-band",
                    x,
                    cy - 4.5,
                    14.0,
                    9.0,
                    b.color,
                    b.opacity.max(0.25),
                    "#999999",
                ),
                Entry::Bar(color) => r.svg().line(x + 7.0, cy - 5.0, x + 7.0, cy + 5.0, color, 3.0),
            }
            let room = if legend.right {
                px + pw - PAD - (x + 18.0)
            } else {
                (inner - (x - x0) - 18.0).min(e.width() - 20.0 + 1.0)
            };
            let label = fit(e.label(), TEXT_PX, room);
            r.text(
                x + 18.0,
                cy + 0.35 * TEXT_PX,
                TEXT_PX,
                Anchor::Start,
                false,
                INK,
                &label,
            );
            x += e.width().min(inner) + 10.0;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Start and end tags balance (a minimal well-formedness check without an XML crate).
    pub(crate) fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg"), "{}", &svg[..svg.len().min(80)]);
        let mut stack: Vec<&str> = Vec::new();
        let mut rest = svg;
        while let Some(open) = rest.find('<') {
            let close = rest[open..].find('>').expect("unclosed tag") + open;
            let tag = &rest[open + 1..close];
            assert!(!tag.contains('<'), "'<' inside a tag: {tag}");
            if let Some(name) = tag.strip_prefix('/') {
                assert_eq!(stack.pop(), Some(name.trim()), "mismatched </{name}>");
            } else if !tag.ends_with('/') {
                stack.push(tag.split_whitespace().next().unwrap_or(""));
            }
            rest = &rest[close + 1..];
        }
        assert!(stack.is_empty(), "unclosed: {stack:?}");
        assert!(svg.ends_with("</svg>"));
    }

    /// No two text boxes overlap, and each panel's texts lie inside its rectangle.
    pub(crate) fn assert_layout_clean(r: &Rendered) {
        for (i, a) in r.texts.iter().enumerate() {
            if let Some(p) = a.panel {
                let (x, y, w, h) = r.panels[p];
                assert!(
                    a.x0 >= x - 0.01 && a.x1 <= x + w + 0.01 && a.y0 >= y - 0.01 && a.y1 <= y + h + 0.01,
                    "text {a:?} leaves panel {p} {:?}",
                    r.panels[p]
                );
            }
            for b in &r.texts[i + 1..] {
                let overlap = a.x0 < b.x1 && b.x0 < a.x1 && a.y0 < b.y1 && b.y0 < a.y1;
                assert!(!overlap, "texts overlap: {a:?} {b:?}");
            }
        }
    }

    pub(crate) const T0: f64 = 1_735_689_600.0; // 2025-01-01

    fn line_panel(n_lines: usize, n_points: usize) -> Panel {
        Panel {
            title: "TAM % of normal per finger".into(),
            note: Some("higher is better".into()),
            y_unit: "% of normal".into(),
            kind: PanelKind::Lines(
                (0..n_lines)
                    .map(|k| Line {
                        label: format!("series {k} with a long label"),
                        points: (0..n_points)
                            .map(|i| (T0 + i as f64 * 3.0 * SECONDS_PER_DAY, 40.0 + 2.0 * i as f64 + k as f64))
                            .collect(),
                    })
                    .collect(),
            ),
            bands: vec![Band {
                lo: 75.0,
                hi: 100.0,
                label: "good 75–100 %".into(),
                color: "#59a14f",
                opacity: 0.15,
            }],
            y_include: vec![0.0, 100.0],
            full_width: true,
        }
    }

    fn range_panel(title: &str) -> Panel {
        Panel {
            title: title.into(),
            note: None,
            y_unit: "degrees".into(),
            kind: PanelKind::Ranges(
                ["MCP", "PIP", "DIP"]
                    .iter()
                    .map(|j| RangeGroup {
                        label: (*j).into(),
                        bars: (0..12)
                            .map(|i| {
                                (
                                    T0 + i as f64 * 7.0 * SECONDS_PER_DAY,
                                    -5.0 + i as f64,
                                    50.0 + 2.0 * i as f64,
                                )
                            })
                            .collect(),
                        band: Some(0),
                    })
                    .collect(),
            ),
            bands: vec![Band {
                lo: -30.0,
                hi: 90.0,
                label: "AAOS normal active range".into(),
                color: "#4e79a7",
                opacity: 0.12,
            }],
            y_include: vec![0.0],
            full_width: false,
        }
    }

    #[test]
    fn panels_are_groups_with_rects_and_the_layout_is_clean_at_every_width() {
        let chart = Chart {
            title: "A-0001 · right hand · 2025-01-01 to 2025-03-20".into(),
            panels: vec![
                line_panel(5, 26),
                range_panel("Index"),
                range_panel("Middle"),
                range_panel("Ring"),
                range_panel("Little"),
                range_panel("Thumb"),
                line_panel(1, 1),
            ],
        };
        for width in [200, 320, 480, 640, 700, 800, 1200, 2000] {
            let r = render(&chart, width, 0).unwrap();
            assert_well_formed(&r.svg);
            assert_layout_clean(&r);
            assert_eq!(r.svg.matches(r#"<g class="panel""#).count(), 7);
            assert_eq!(r.svg.matches(r#"class="panel-frame""#).count(), 7);
            assert_eq!(r.panels.len(), 7);
            // Every font size is at least 9 px; one font family.
            for part in r.svg.split(r#"font-size=""#).skip(1) {
                let size: f64 = part.split('"').next().unwrap().parse().unwrap();
                assert!(size >= 9.0, "{size}");
            }
            assert_eq!(r.svg.matches("font-family=").count(), 1);
            assert!(r.svg.contains(r#"font-family="DejaVu Sans""#));
        }
        // Small multiples share rows: three per row at 800 px, two at 480.
        let r = render(&chart, 800, 0).unwrap();
        assert_eq!(r.panels[1].1, r.panels[3].1);
        assert!(r.panels[4].1 > r.panels[1].1);
        let r = render(&chart, 480, 0).unwrap();
        assert_eq!(r.panels[1].1, r.panels[2].1);
        assert!(r.panels[3].1 > r.panels[1].1);
    }

    #[test]
    fn a_larger_height_stretches_and_a_smaller_one_is_exceeded() {
        let chart = Chart {
            title: "t".into(),
            panels: vec![line_panel(2, 3), line_panel(2, 3), line_panel(1, 3)],
        };
        let natural = render(&chart, 800, 0).unwrap().height;
        assert!((render(&chart, 800, 1000).unwrap().height - 1000.0).abs() < 1e-9);
        assert!(natural > 300.0, "{natural}");
        assert!((render(&chart, 800, 300).unwrap().height - natural).abs() < 1e-9);
    }

    #[test]
    fn sizes_outside_the_range_are_rejected() {
        let chart = Chart {
            title: "t".into(),
            panels: vec![],
        };
        for (w, h, dimension, value) in [
            (199, 480, "width", 199),
            (0, 480, "width", 0),
            (4001, 480, "width", 4001),
            (800, 199, "height", 199),
            (800, 5000, "height", 5000),
        ] {
            assert_eq!(
                render(&chart, w, h).map(|r| r.svg),
                Err(ChartError::BadSize { dimension, value })
            );
        }
        assert!(render(&chart, 800, 0).unwrap().svg.contains("no sessions"));
    }

    #[test]
    fn helpers() {
        assert_eq!(iso_date(0.0), "1970-01-01");
        assert_eq!(iso_date(T0), "2025-01-01");
        assert_eq!(iso_date(951_782_400.0), "2000-02-29");
        assert_eq!(iso_date(-86_400.0), "1969-12-31");
        assert_eq!(day_month(T0 + 7.0 * SECONDS_PER_DAY), "8 Jan");
        let (a, b, t) = ticks(3.0, 97.0, 6);
        assert_eq!((a, b), (0.0, 100.0));
        assert_eq!(t, [0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
        assert_eq!(tick_label(-0.0, 1.0), "0");
        assert_eq!(tick_label(-30.0, 10.0), "−30");
        assert_eq!(tick_label(0.25, 0.25), "0.25");
        assert_eq!(tick_label(1.5, 0.5), "1.5");
        assert_eq!(fit("abcdef", 10.0, 1000.0), "abcdef");
        let cut = fit("a long title that does not fit", 10.0, 60.0);
        assert!(cut.ends_with('…') && text_width(&cut, 10.0) <= 60.0, "{cut}");
        assert_eq!(fit("abc", 10.0, 1.0), "");
    }
}
