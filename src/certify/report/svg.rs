//! A tiny SVG plotting kit for the certificate report: linear and log scales with ticks, axes,
//! polylines, vertical and horizontal rules, shaded bands, rectangles, text and a legend.
//!
//! Invariants: every coordinate written is finite and inside the figure (data are clamped to
//! the plot area), every string is XML-escaped, and nothing refers to anything outside the
//! document (no fonts, images or scripts). Values a scale cannot show (NaN, ±∞, or ≤ 0 on a
//! log axis) break a line instead of being drawn, and are counted so captions can say so.

use std::fmt::Write;

/// Escape text for HTML and SVG content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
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

/// A compact human form of a number: 4 significant digits, scientific when very large or
/// small, and words for what is not a number.
pub fn fmt_num(x: f64) -> String {
    if x.is_nan() {
        return "NaN".into();
    }
    if x.is_infinite() {
        return if x > 0.0 {
            "∞".into()
        } else {
            "−∞".into()
        };
    }
    if x == 0.0 {
        return "0".into();
    }
    let a = x.abs();
    if !(1e-3..1e5).contains(&a) {
        let s = format!("{x:.3e}");
        // 1.230e-5 → 1.23e-5
        if let Some((mantissa, exponent)) = s.split_once('e') {
            let mantissa = trim_zeros(mantissa);
            return format!("{mantissa}e{exponent}");
        }
        return s;
    }
    let digits = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
    trim_zeros(&format!("{x:.digits$}")).to_owned()
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// A coordinate as written into the SVG: always finite.
fn c(v: f64) -> String {
    let v = if v.is_finite() { v } else { 0.0 };
    format!("{v:.1}")
}

/// One axis: the data range it shows and how.
#[derive(Clone, Debug)]
pub struct Axis {
    pub min: f64,
    pub max: f64,
    pub log: bool,
    pub label: String,
    /// Replace the numeric ticks by these (value, label) pairs (categorical rows).
    pub ticks: Option<Vec<(f64, String)>>,
}

impl Axis {
    /// An axis covering the finite (and, for log, positive) `values`, with a little padding
    /// on linear axes and whole decades on log axes. Falls back to [0, 1] or [0.1, 10].
    pub fn fit(values: impl IntoIterator<Item = f64>, log: bool, label: &str) -> Axis {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            if v.is_finite() && (!log || v > 0.0) {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        let (min, max) = if log {
            if lo > hi {
                (0.1, 10.0)
            } else {
                let a = lo.log10().floor();
                let mut b = hi.log10().ceil();
                if b <= a {
                    b = a + 1.0;
                }
                (10f64.powf(a), 10f64.powf(b))
            }
        } else if lo > hi {
            (0.0, 1.0)
        } else if lo == hi {
            let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
            (lo - pad, hi + pad)
        } else {
            let pad = (hi - lo) * 0.04;
            (lo - pad, hi + pad)
        };
        Axis {
            min,
            max,
            log,
            label: label.to_owned(),
            ticks: None,
        }
    }

    /// A linear axis over exactly [min, max].
    pub fn exact(min: f64, max: f64, label: &str) -> Axis {
        let (min, max) = if min.is_finite() && max.is_finite() && min < max {
            (min, max)
        } else if min.is_finite() {
            (min - 0.5, min + 0.5)
        } else {
            (0.0, 1.0)
        };
        Axis {
            min,
            max,
            log: false,
            label: label.to_owned(),
            ticks: None,
        }
    }

    /// Whether the scale can place `v`.
    pub fn shows(&self, v: f64) -> bool {
        v.is_finite() && (!self.log || v > 0.0)
    }

    /// Fraction along the axis (0 at `min`, 1 at `max`), clamped to a little beyond [0, 1]
    /// so that far outliers stay inside the figure.
    fn unit(&self, v: f64) -> f64 {
        let t = if self.log {
            (v.log10() - self.min.log10()) / (self.max.log10() - self.min.log10())
        } else {
            (v - self.min) / (self.max - self.min)
        };
        if t.is_finite() {
            t.clamp(-0.02, 1.02)
        } else {
            0.0
        }
    }

    fn tick_values(&self) -> Vec<(f64, String)> {
        if let Some(ticks) = &self.ticks {
            return ticks.clone();
        }
        if self.log {
            let a = self.min.log10().round() as i32;
            let b = self.max.log10().round() as i32;
            let step = ((b - a) as f64 / 8.0).ceil().max(1.0) as i32;
            (a..=b)
                .step_by(step as usize)
                .map(|e| (10f64.powi(e), format!("1e{e}")))
                .map(|(v, label)| match label.as_str() {
                    "1e0" => (v, "1".to_owned()),
                    "1e1" => (v, "10".to_owned()),
                    "1e-1" => (v, "0.1".to_owned()),
                    _ => (v, label),
                })
                .collect()
        } else {
            let span = self.max - self.min;
            let raw = span / 6.0;
            let magnitude = 10f64.powf(raw.log10().floor());
            let step = [1.0, 2.0, 2.5, 5.0, 10.0]
                .into_iter()
                .map(|m| m * magnitude)
                .find(|s| *s >= raw)
                .unwrap_or(10.0 * magnitude);
            let first = (self.min / step).ceil() as i64;
            let last = (self.max / step).floor() as i64;
            (first..=last)
                .map(|i| {
                    let v = i as f64 * step;
                    // Snap −0 and rounding noise near zero.
                    let v = if v.abs() < step * 1e-9 { 0.0 } else { v };
                    (v, fmt_num(v))
                })
                .collect()
        }
    }
}

/// Stroke style of a line-like mark.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stroke {
    Solid,
    Dashed,
    Dotted,
}

impl Stroke {
    fn dasharray(self) -> &'static str {
        match self {
            Stroke::Solid => "",
            Stroke::Dashed => r#" stroke-dasharray="6 4""#,
            Stroke::Dotted => r#" stroke-dasharray="2 3""#,
        }
    }
}

/// Something drawn in data coordinates.
#[derive(Clone, Debug)]
pub enum Mark {
    /// A polyline through the points, broken where a point cannot be shown.
    Line {
        points: Vec<(f64, f64)>,
        color: &'static str,
        stroke: Stroke,
        width: f64,
        dots: bool,
    },
    /// A vertical rule across the plot at `x`.
    VRule {
        x: f64,
        color: &'static str,
        stroke: Stroke,
    },
    /// A horizontal rule across the plot at `y`.
    HRule {
        y: f64,
        color: &'static str,
        stroke: Stroke,
        label: Option<String>,
    },
    /// A band over [x0, x1] spanning the plot's height.
    XBand {
        x0: f64,
        x1: f64,
        color: &'static str,
        opacity: f64,
    },
    /// A rectangle [x0, x1] × [y0, y1].
    Rect {
        x0: f64,
        x1: f64,
        y0: f64,
        y1: f64,
        color: &'static str,
        opacity: f64,
        title: Option<String>,
    },
    /// Text anchored at a data point (`anchor` is `start`, `middle` or `end`), shifted right
    /// by `dx` pixels.
    Text {
        x: f64,
        y: f64,
        dx: f64,
        text: String,
        anchor: &'static str,
        size: f64,
    },
}

/// What a legend entry looks like.
#[derive(Clone, Copy, Debug)]
pub enum Swatch {
    Line(&'static str, Stroke),
    Area(&'static str, f64),
}

/// A figure: one plot with its axes and legend.
#[derive(Clone, Debug)]
pub struct Figure {
    pub title: String,
    pub width: f64,
    pub plot_height: f64,
    pub left: f64,
    pub right: f64,
    pub x: Axis,
    pub y: Axis,
    pub marks: Vec<Mark>,
    /// Marks drawn without clipping to the plot area (labels in the margins).
    pub labels: Vec<Mark>,
    pub legend: Vec<(Swatch, String)>,
}

/// A rendered figure and how many data values it could not show.
pub struct Rendered {
    pub svg: String,
    pub hidden: usize,
}

const TOP: f64 = 34.0;
const BOTTOM: f64 = 46.0;
const LEGEND_ROW: f64 = 20.0;

impl Figure {
    pub fn new(title: &str, x: Axis, y: Axis) -> Figure {
        Figure {
            title: title.to_owned(),
            width: 960.0,
            plot_height: 300.0,
            left: 78.0,
            right: 24.0,
            x,
            y,
            marks: Vec::new(),
            labels: Vec::new(),
            legend: Vec::new(),
        }
    }

    pub fn mark(&mut self, mark: Mark) -> &mut Self {
        self.marks.push(mark);
        self
    }

    pub fn legend(&mut self, swatch: Swatch, label: &str) -> &mut Self {
        self.legend.push((swatch, label.to_owned()));
        self
    }

    fn px(&self, x: f64) -> f64 {
        self.left + self.x.unit(x) * (self.width - self.left - self.right)
    }

    fn py(&self, y: f64) -> f64 {
        TOP + (1.0 - self.y.unit(y)) * self.plot_height
    }

    /// Legend entries laid out left to right, wrapping; returns (x, y) per entry and rows.
    fn legend_layout(&self) -> (Vec<(f64, f64)>, usize) {
        let mut at = Vec::with_capacity(self.legend.len());
        let (mut x, mut row) = (self.left, 0usize);
        for (_, label) in &self.legend {
            let w = 34.0 + 6.8 * label.chars().count() as f64 + 18.0;
            if x + w > self.width - self.right && x > self.left {
                x = self.left;
                row += 1;
            }
            at.push((x, row as f64));
            x += w;
        }
        let rows = if self.legend.is_empty() { 0 } else { row + 1 };
        (at, rows)
    }

    pub fn render(&self) -> Rendered {
        let (legend_at, legend_rows) = self.legend_layout();
        let height = TOP + self.plot_height + BOTTOM + legend_rows as f64 * LEGEND_ROW + 6.0;
        let (x0, x1) = (self.left, self.width - self.right);
        let (y0, y1) = (TOP, TOP + self.plot_height);
        let mut hidden = 0usize;
        let mut s = String::new();
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" aria-label="{title}" class="fig">"#,
            w = c(self.width),
            h = c(height),
            title = escape(&self.title)
        );
        let _ = write!(s, "<title>{}</title>", escape(&self.title));
        let _ = write!(
            s,
            r##"<rect x="{}" y="{}" width="{}" height="{}" fill="#fff" stroke="#bbb"/>"##,
            c(x0),
            c(y0),
            c(x1 - x0),
            c(y1 - y0)
        );
        // Grid and ticks first so data draw over them.
        for (v, label) in self.x.tick_values() {
            if !self.x.shows(v) {
                continue;
            }
            let px = self.px(v);
            let _ = write!(
                s,
                r##"<line x1="{p}" y1="{a}" x2="{p}" y2="{b}" stroke="#eee"/><line x1="{p}" y1="{b}" x2="{p}" y2="{t}" stroke="#555"/><text x="{p}" y="{l}" text-anchor="middle" class="tick">{label}</text>"##,
                p = c(px),
                a = c(y0),
                b = c(y1),
                t = c(y1 + 5.0),
                l = c(y1 + 18.0),
                label = escape(&label)
            );
        }
        for (v, label) in self.y.tick_values() {
            if !self.y.shows(v) {
                continue;
            }
            let py = self.py(v);
            let _ = write!(
                s,
                r##"<line x1="{a}" y1="{p}" x2="{b}" y2="{p}" stroke="#eee"/><line x1="{t}" y1="{p}" x2="{a}" y2="{p}" stroke="#555"/><text x="{l}" y="{q}" text-anchor="end" class="tick">{label}</text>"##,
                p = c(py),
                q = c(py + 4.0),
                a = c(x0),
                b = c(x1),
                t = c(x0 - 5.0),
                l = c(x0 - 8.0),
                label = escape(&label)
            );
        }
        let _ = write!(
            s,
            r#"<clipPath id="clip-{id}"><rect x="{x}" y="{y}" width="{w}" height="{h}"/></clipPath><g clip-path="url(#clip-{id})">"#,
            id = clip_id(&self.title),
            x = c(x0),
            y = c(y0),
            w = c(x1 - x0),
            h = c(y1 - y0)
        );
        for mark in &self.marks {
            hidden += self.render_mark(&mut s, mark);
        }
        s.push_str("</g>");
        for mark in &self.labels {
            hidden += self.render_mark(&mut s, mark);
        }
        // Axes labels and title.
        let _ = write!(
            s,
            r#"<text x="{}" y="20" class="ftitle">{}</text>"#,
            c(x0),
            escape(&self.title)
        );
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle" class="alabel">{}</text>"#,
            c((x0 + x1) / 2.0),
            c(y1 + 36.0),
            escape(&self.x.label)
        );
        let _ = write!(
            s,
            r#"<text transform="translate(16 {}) rotate(-90)" text-anchor="middle" class="alabel">{}</text>"#,
            c((y0 + y1) / 2.0),
            escape(&self.y.label)
        );
        for ((swatch, label), (lx, row)) in self.legend.iter().zip(legend_at) {
            let ly = y1 + BOTTOM + row * LEGEND_ROW + 4.0;
            match swatch {
                Swatch::Line(color, stroke) => {
                    let _ = write!(
                        s,
                        r#"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="{color}" stroke-width="2.5"{}/>"#,
                        c(lx),
                        c(ly),
                        c(lx + 28.0),
                        c(ly),
                        stroke.dasharray()
                    );
                }
                Swatch::Area(color, opacity) => {
                    let _ = write!(
                        s,
                        r#"<rect x="{}" y="{}" width="28" height="12" fill="{color}" fill-opacity="{}" stroke="{color}"/>"#,
                        c(lx),
                        c(ly - 6.0),
                        opacity_str(*opacity)
                    );
                }
            }
            let _ = write!(
                s,
                r#"<text x="{}" y="{}" class="legend">{}</text>"#,
                c(lx + 34.0),
                c(ly + 4.0),
                escape(label)
            );
        }
        s.push_str("</svg>");
        Rendered { svg: s, hidden }
    }

    /// Writes one mark; returns how many data values it could not show.
    fn render_mark(&self, s: &mut String, mark: &Mark) -> usize {
        let (x0, x1) = (self.left, self.width - self.right);
        let (y0, y1) = (TOP, TOP + self.plot_height);
        match mark {
            Mark::Line {
                points,
                color,
                stroke,
                width,
                dots,
            } => {
                let mut hidden = 0;
                let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
                for &(x, y) in points {
                    if self.x.shows(x) && self.y.shows(y) {
                        runs.last_mut()
                            .expect("never empty")
                            .push((self.px(x), self.py(y)));
                    } else {
                        hidden += 1;
                        if !runs.last().expect("never empty").is_empty() {
                            runs.push(Vec::new());
                        }
                    }
                }
                for run in runs.iter().filter(|r| !r.is_empty()) {
                    if run.len() > 1 {
                        let pts: Vec<String> = run
                            .iter()
                            .map(|(x, y)| format!("{},{}", c(*x), c(*y)))
                            .collect();
                        let _ = write!(
                            s,
                            r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="{}" stroke-linejoin="round"{}/>"#,
                            pts.join(" "),
                            c(*width),
                            stroke.dasharray()
                        );
                    }
                    if *dots || run.len() == 1 {
                        for (x, y) in run {
                            let _ = write!(
                                s,
                                r#"<circle cx="{}" cy="{}" r="2.2" fill="{color}"/>"#,
                                c(*x),
                                c(*y)
                            );
                        }
                    }
                }
                hidden
            }
            Mark::VRule { x, color, stroke } => {
                if !self.x.shows(*x) {
                    return 1;
                }
                let px = self.px(*x);
                let _ = write!(
                    s,
                    r#"<line x1="{p}" y1="{}" x2="{p}" y2="{}" stroke="{color}" stroke-width="1.5"{}/>"#,
                    c(y0),
                    c(y1),
                    stroke.dasharray(),
                    p = c(px)
                );
                0
            }
            Mark::HRule {
                y,
                color,
                stroke,
                label,
            } => {
                if !self.y.shows(*y) {
                    return 1;
                }
                let py = self.py(*y);
                let _ = write!(
                    s,
                    r#"<line x1="{}" y1="{p}" x2="{}" y2="{p}" stroke="{color}" stroke-width="1.5"{}/>"#,
                    c(x0),
                    c(x1),
                    stroke.dasharray(),
                    p = c(py)
                );
                if let Some(label) = label {
                    let _ = write!(
                        s,
                        r#"<text x="{}" y="{}" text-anchor="end" class="note" fill="{color}">{}</text>"#,
                        c(x1 - 4.0),
                        c(py - 4.0),
                        escape(label)
                    );
                }
                0
            }
            Mark::XBand {
                x0: a,
                x1: b,
                color,
                opacity,
            } => {
                if !(self.x.shows(*a) && self.x.shows(*b)) {
                    return 1;
                }
                let (pa, pb) = (self.px(*a), self.px(*b));
                let _ = write!(
                    s,
                    r#"<rect x="{}" y="{}" width="{}" height="{}" fill="{color}" fill-opacity="{}"/>"#,
                    c(pa.min(pb)),
                    c(y0),
                    c((pb - pa).abs().max(0.8)),
                    c(y1 - y0),
                    opacity_str(*opacity)
                );
                0
            }
            Mark::Rect {
                x0: a,
                x1: b,
                y0: ya,
                y1: yb,
                color,
                opacity,
                title,
            } => {
                if ![*a, *b].iter().all(|v| self.x.shows(*v))
                    || ![*ya, *yb].iter().all(|v| self.y.shows(*v))
                {
                    return 1;
                }
                let (pa, pb) = (self.px(*a), self.px(*b));
                let (qa, qb) = (self.py(*ya), self.py(*yb));
                let _ = write!(
                    s,
                    r#"<rect x="{}" y="{}" width="{}" height="{}" fill="{color}" fill-opacity="{}">"#,
                    c(pa.min(pb)),
                    c(qa.min(qb)),
                    c((pb - pa).abs().max(1.5)),
                    c((qb - qa).abs()),
                    opacity_str(*opacity)
                );
                if let Some(title) = title {
                    let _ = write!(s, "<title>{}</title>", escape(title));
                }
                s.push_str("</rect>");
                0
            }
            Mark::Text {
                x,
                y,
                dx,
                text,
                anchor,
                size,
            } => {
                if !(self.x.shows(*x) && self.y.shows(*y)) {
                    return 1;
                }
                let _ = write!(
                    s,
                    r#"<text x="{}" y="{}" text-anchor="{anchor}" font-size="{}">{}</text>"#,
                    c(self.px(*x) + dx),
                    c(self.py(*y)),
                    c(*size),
                    escape(text)
                );
                0
            }
        }
    }
}

fn opacity_str(opacity: f64) -> String {
    let o = if opacity.is_finite() {
        opacity.clamp(0.0, 1.0)
    } else {
        1.0
    };
    format!("{o:.2}")
}

/// A stable id made of the title's ASCII letters and digits (clip paths must not collide
/// between the figures of one page).
fn clip_id(title: &str) -> String {
    let mut id: String = title
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(24)
        .collect();
    let hash = title
        .bytes()
        .fold(0u32, |h, b| h.wrapping_mul(31).wrapping_add(u32::from(b)));
    let _ = write!(id, "{hash:08x}");
    id
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_print_compactly_and_non_numbers_print_as_words() {
        assert_eq!(fmt_num(0.0), "0");
        assert_eq!(fmt_num(1.0), "1");
        assert_eq!(fmt_num(0.125), "0.125");
        assert_eq!(fmt_num(1234.5678), "1235");
        assert_eq!(fmt_num(12.345678), "12.35");
        assert_eq!(fmt_num(1.5e-7), "1.5e-7");
        assert_eq!(fmt_num(-2.0e9), "-2e9");
        assert_eq!(fmt_num(f64::NAN), "NaN");
        assert_eq!(fmt_num(f64::INFINITY), "∞");
    }

    #[test]
    fn escaping_neutralises_markup_and_quotes() {
        assert_eq!(
            escape(r#"<a href="x">&'</a>"#),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;&lt;/a&gt;"
        );
    }

    #[test]
    fn a_log_axis_spans_whole_decades_and_ignores_what_it_cannot_show() {
        let axis = Axis::fit([0.03, 4.0, 0.0, -1.0, f64::NAN, f64::INFINITY], true, "y");
        assert_eq!((axis.min, axis.max), (0.01, 10.0));
        let ticks: Vec<String> = axis.tick_values().into_iter().map(|t| t.1).collect();
        assert_eq!(ticks, ["1e-2", "0.1", "1", "10"]);
    }

    #[test]
    fn linear_ticks_are_round_numbers_inside_the_range() {
        let axis = Axis::exact(0.0, 1.0, "τ");
        let ticks: Vec<String> = axis.tick_values().into_iter().map(|t| t.1).collect();
        assert_eq!(ticks, ["0", "0.2", "0.4", "0.6", "0.8", "1"]);
        let axis = Axis::exact(-3.0, 7.0, "x");
        assert!(axis
            .tick_values()
            .iter()
            .all(|(v, _)| (-3.0..=7.0).contains(v)));
    }

    #[test]
    fn an_empty_or_degenerate_axis_still_has_a_range() {
        let axis = Axis::fit([], false, "y");
        assert!(axis.min < axis.max);
        let axis = Axis::fit([2.0, 2.0], false, "y");
        assert!(axis.min < 2.0 && 2.0 < axis.max);
        let axis = Axis::fit([0.0, f64::NAN], true, "y");
        assert!(axis.min > 0.0 && axis.min < axis.max);
    }

    #[test]
    fn a_line_breaks_at_values_it_cannot_show_and_counts_them() {
        let mut figure = Figure::new(
            "t",
            Axis::exact(0.0, 4.0, "x"),
            Axis::fit([1.0, 100.0], true, "y"),
        );
        figure.mark(Mark::Line {
            points: vec![
                (0.0, 1.0),
                (1.0, 10.0),
                (2.0, 0.0),
                (3.0, f64::NAN),
                (4.0, 100.0),
            ],
            color: "#000",
            stroke: Stroke::Solid,
            width: 1.0,
            dots: false,
        });
        let rendered = figure.render();
        assert_eq!(rendered.hidden, 2);
        assert_eq!(rendered.svg.matches("<polyline").count(), 1);
        // The lone last point is still visible as a dot.
        assert_eq!(rendered.svg.matches("<circle").count(), 1);
    }
}
