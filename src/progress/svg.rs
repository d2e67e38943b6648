//! A small SVG writer and the text metrics the chart layout uses.
//!
//! The charts name one font, DejaVu Sans (Debian's `fonts-dejavu-core`), and lay text out with
//! its advance widths, rounded up: the layout reserves at least the width the browser draws, so
//! labels placed side by side never touch. Pure string building, no I/O.

use std::fmt::Write;

/// The one font family of every chart.
pub const FONT_FAMILY: &str = "DejaVu Sans";

/// Advance width of `c` in DejaVu Sans, in em, rounded up (from the font's hmtx: digits 0.636,
/// space 0.318, lower case 0.28 to 0.98, upper case 0.30 to 0.99).
fn advance_em(c: char) -> f64 {
    match c {
        '0'..='9' => 0.64,
        ' ' | '.' | ',' | ':' | ';' | '!' | '|' | '\'' => 0.34,
        'i' | 'j' | 'l' => 0.3,
        'f' | 't' | 'r' | 'I' | 'J' | '(' | ')' | '[' | ']' | '/' => 0.42,
        'm' => 0.98,
        'w' => 0.84,
        'W' => 1.0,
        'M' => 0.88,
        'a'..='z' => 0.64,
        'A'..='Z' => 0.8,
        '%' => 0.96,
        '°' => 0.52,
        '–' | '-' => 0.52,
        '≥' | '≤' | '±' | '+' | '=' | '<' | '>' => 0.84,
        '·' => 0.34,
        '…' | '—' => 1.0,
        _ => 0.9,
    }
}

/// Width of `s` drawn at `size` px, rounded up.
pub fn text_width(s: &str, size: f64) -> f64 {
    s.chars().map(advance_em).sum::<f64>() * size
}

/// `s` with the XML special characters escaped.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Horizontal anchor of a text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

impl Anchor {
    fn name(self) -> &'static str {
        match self {
            Anchor::Start => "start",
            Anchor::Middle => "middle",
            Anchor::End => "end",
        }
    }
}

/// An SVG document being written.
pub struct Svg {
    out: String,
}

/// A number with at most 2 decimals (coordinates; finite by construction, NaN written as 0).
pub fn num(x: f64) -> String {
    if !x.is_finite() {
        return "0".to_owned();
    }
    let s = format!("{x:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".to_owned() } else { s.to_owned() }
}

impl Svg {
    /// A `width` x `height` document with a white background.
    pub fn new(width: f64, height: f64) -> Svg {
        let mut out = String::with_capacity(16 * 1024);
        let (w, h) = (num(width), num(height));
        let _ = write!(
            out,
            r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="{FONT_FAMILY}" font-size="10"><rect x="0" y="0" width="{w}" height="{h}" fill="#ffffff"/>"##
        );
        Svg { out }
    }

    /// Opens a group with `class` (and a `data-name` naming what it shows).
    pub fn open_group(&mut self, class: &str, name: &str) {
        let _ = write!(
            self.out,
            r#"<g class="{}" data-name="{}">"#,
            escape(class),
            escape(name)
        );
    }

    pub fn close_group(&mut self) {
        self.out.push_str("</g>");
    }

    /// A rectangle; `fill` / `stroke` are SVG paints ("none" allowed), `opacity` the fill's.
    #[allow(clippy::too_many_arguments)]
    pub fn rect(&mut self, class: &str, x: f64, y: f64, w: f64, h: f64, fill: &str, opacity: f64, stroke: &str) {
        let _ = write!(
            self.out,
            r#"<rect class="{class}" x="{}" y="{}" width="{}" height="{}" fill="{fill}" fill-opacity="{}" stroke="{stroke}"/>"#,
            num(x),
            num(y),
            num(w.max(0.0)),
            num(h.max(0.0)),
            num(opacity)
        );
    }

    /// A straight line.
    pub fn line(&mut self, x1: f64, y1: f64, x2: f64, y2: f64, stroke: &str, width: f64) {
        let _ = write!(
            self.out,
            r#"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="{stroke}" stroke-width="{}"/>"#,
            num(x1),
            num(y1),
            num(x2),
            num(y2),
            num(width)
        );
    }

    /// A polyline through `points` (nothing for fewer than two).
    pub fn polyline(&mut self, points: &[(f64, f64)], stroke: &str, width: f64) {
        if points.len() < 2 {
            return;
        }
        let pts: Vec<String> = points.iter().map(|(x, y)| format!("{},{}", num(*x), num(*y))).collect();
        let _ = write!(
            self.out,
            r#"<polyline points="{}" fill="none" stroke="{stroke}" stroke-width="{}"/>"#,
            pts.join(" "),
            num(width)
        );
    }

    pub fn circle(&mut self, x: f64, y: f64, r: f64, fill: &str) {
        let _ = write!(
            self.out,
            r#"<circle cx="{}" cy="{}" r="{}" fill="{fill}"/>"#,
            num(x),
            num(y),
            num(r)
        );
    }

    /// A text with its baseline at `y`.
    #[allow(clippy::too_many_arguments)]
    pub fn text(&mut self, x: f64, y: f64, size: f64, anchor: Anchor, weight_bold: bool, fill: &str, s: &str) {
        let weight = if weight_bold { r#" font-weight="bold""# } else { "" };
        let _ = write!(
            self.out,
            r#"<text x="{}" y="{}" font-size="{}" text-anchor="{}" fill="{fill}"{weight}>{}</text>"#,
            num(x),
            num(y),
            num(size),
            anchor.name(),
            escape(s)
        );
    }

    pub fn finish(mut self) -> String {
        self.out.push_str("</svg>");
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_numbers_and_widths() {
        assert_eq!(escape(r#"<a & "b">'"#), "&lt;a &amp; &quot;b&quot;&gt;&#39;");
        assert_eq!(num(1.0), "1");
        assert_eq!(num(1.256), "1.26");
        assert_eq!(num(-0.001), "0");
        assert_eq!(num(f64::NAN), "0");
        // "100" in DejaVu Sans is 3 x 0.636 em: the estimate is not below it.
        assert!(text_width("100", 10.0) >= 19.08);
        assert!(text_width("Index", 10.0) > text_width("Ind", 10.0));
        let mut svg = Svg::new(100.0, 50.0);
        svg.open_group("panel", "x<y");
        svg.text(1.0, 2.0, 9.0, Anchor::End, false, "#000", "a&b");
        svg.close_group();
        let s = svg.finish();
        assert!(s.starts_with("<svg") && s.ends_with("</svg>"));
        assert!(s.contains(r#"font-family="DejaVu Sans""#));
        assert!(s.contains(r#"data-name="x&lt;y""#) && s.contains(">a&amp;b</text>"));
    }
}
