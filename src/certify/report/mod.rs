//! The certificate as one self-contained HTML page (SPEC §2.5): a summary with the three drift
//! bounds against the true drift, automatic findings (a bound below the true drift is shown,
//! never hidden), four SVG figures with captions, and tables of kinks, segments, prefixes,
//! tubes and gap-safe regions.
//!
//! [`render`] is a pure function of the certificate: no I/O, no clock, no randomness. The page
//! has inline CSS and inline SVG only, no scripts and no external URLs (the one URL in it is
//! the SVG namespace, which browsers never fetch), so it can be mailed or archived as is.
//! Every piece of text from the certificate is escaped.

pub mod svg;

#[cfg(test)]
pub(crate) mod fixture;

use std::fmt::Write;

use svg::{escape, fmt_num, Axis, Figure, Mark, Stroke, Swatch};

use super::output::{Certificate, IntervalReport};
use super::PathInput;

/// SPEC §2.1's default regular margin ξ, used when the input does not set one.
pub const DEFAULT_XI: f64 = 0.01;

/// Tube origins drawn in figure 4 at most (all of them are in the table).
const MAX_TUBE_ORIGINS: usize = 6;

/// Relative slack below which a bound is still taken to hold (quadrature rounding).
const HOLD_TOLERANCE: f64 = 1e-9;

/// What the certificate does not carry but the report can use.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReportOptions {
    /// The regular margin ξ the certificate was computed with; inferred from the points when
    /// unknown (and the figure says so).
    pub xi: Option<f64>,
}

impl ReportOptions {
    pub fn from_input(input: &PathInput) -> ReportOptions {
        ReportOptions {
            xi: Some(input.options.xi.unwrap_or(DEFAULT_XI)),
        }
    }
}

const BLUE: &str = "#1f5fbf";
const GREEN: &str = "#2e8b3d";
const RED: &str = "#c8322d";
const PURPLE: &str = "#7b3fa8";
const ORANGE: &str = "#d9822b";
const BLACK: &str = "#222";
const GREY: &str = "#888";

const CSS: &str = r#"
body{font-family:"DejaVu Sans",Helvetica,Arial,sans-serif;color:#222;margin:24px auto;max-width:1000px;padding:0 16px;line-height:1.4}
h1{font-size:24px;margin:0 0 4px}h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid #ddd;padding-bottom:4px}
.sub{color:#555;margin:0 0 16px}
.cards{display:flex;flex-wrap:wrap;gap:16px;align-items:flex-start}
table{border-collapse:collapse;font-size:13px;margin:4px 0 12px}
caption{text-align:left;font-weight:bold;padding:4px 0}
th,td{border:1px solid #ddd;padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#f4f4f4}td.l,th.l{text-align:left}
td.mono{font-family:"DejaVu Sans Mono",monospace;font-size:11px;white-space:normal;word-break:break-all;max-width:260px}
.bad{color:#b00;font-weight:bold}.ok{color:#176b28}
ul.findings{padding-left:20px}ul.findings li{margin:3px 0}
figure{margin:12px 0 20px}figcaption{font-size:13px;color:#444;max-width:960px}
svg.fig{max-width:100%;height:auto;font-family:"DejaVu Sans",Helvetica,Arial,sans-serif}
svg .tick{font-size:11px;fill:#444}svg .alabel{font-size:13px;fill:#222}svg .ftitle{font-size:14px;font-weight:bold;fill:#222}
svg .legend{font-size:12px;fill:#222}svg .note{font-size:11px}
details{margin:8px 0}summary{cursor:pointer;color:#1f5fbf}
"#;

/// The report with what the certificate alone says (ξ inferred).
pub fn render(cert: &Certificate) -> String {
    render_with(cert, &ReportOptions::default())
}

/// The report, using `options` for what the certificate does not carry.
pub fn render_with(cert: &Certificate, options: &ReportOptions) -> String {
    let mut html = String::with_capacity(64 * 1024);
    let sha_short: String = cert.meta.input_sha256.chars().take(12).collect();
    let _ = write!(
        html,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1"><title>Geometry certificate {}</title><style>{CSS}</style></head><body>"#,
        escape(&sha_short)
    );
    let (t0, t1) = tau_range(cert);
    let _ = write!(
        html,
        r#"<h1>Geometry certificate</h1><p class="sub">A path of tabular MDPs with S = {} states, A = {} actions, γ = {}, τ from {} to {}, {} evaluation points · input SHA-256 <code>{}</code></p>"#,
        cert.meta.n_states,
        cert.meta.n_actions,
        fmt_num(cert.meta.gamma),
        fmt_num(t0),
        fmt_num(t1),
        cert.points.len(),
        escape(&sha_short)
    );
    summary(&mut html, cert);
    findings(&mut html, cert);
    html.push_str("<h2>Figures</h2>");
    figure_gap(&mut html, cert, options);
    figure_speed(&mut html, cert);
    figure_drift(&mut html, cert);
    figure_tubes(&mut html, cert);
    tables(&mut html, cert);
    html.push_str("</body></html>\n");
    html
}

/// The τ range of the path: the evaluation points, else the intervals, else [0, 1].
fn tau_range(cert: &Certificate) -> (f64, f64) {
    let taus = cert
        .points
        .iter()
        .map(|p| p.tau)
        .chain(cert.segments.iter().flat_map(|s| [s.tau0, s.tau1]))
        .filter(|t| t.is_finite());
    let (lo, hi) = taus.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
        (lo.min(t), hi.max(t))
    });
    if lo <= hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    }
}

/// bound ÷ true drift, or `None` when the ratio means nothing.
fn ratio(bound: f64, true_drift: f64) -> Option<f64> {
    let r = bound / true_drift;
    (true_drift > 0.0 && r.is_finite()).then_some(r)
}

/// A bound fails if it is (beyond rounding) below the true drift. Non-finite bounds hold
/// vacuously (∞) or say nothing (NaN); neither is a violation.
fn violated(bound: f64, true_drift: f64) -> bool {
    bound.is_finite() && true_drift.is_finite() && bound < true_drift * (1.0 - HOLD_TOLERANCE)
}

fn ratio_cell(bound: f64, true_drift: f64) -> String {
    let class = if violated(bound, true_drift) {
        r#" class="bad""#
    } else {
        ""
    };
    match ratio(bound, true_drift) {
        Some(r) => format!("<td{class}>{}×</td>", fmt_num(r)),
        None => "<td>—</td>".to_owned(),
    }
}

fn summary(html: &mut String, cert: &Certificate) {
    let s = &cert.summary;
    let m = &cert.meta;
    html.push_str(r#"<h2>Summary</h2><div class="cards">"#);
    let _ = write!(
        html,
        r#"<table><caption>Path geometry (Def. 4.1, 4.3)</caption>
<tr><th class="l">path length PL = ∫(‖∂r‖∞ + L<sub>s</sub>·sup‖∂P‖<sub>W1*</sub>) dτ</th><td>{}</td></tr>
<tr><th class="l">curvature Curv</th><td>{}</td></tr>
<tr><th class="l">kink term Φ</th><td>{}</td></tr>
<tr><th class="l">kinks (optimal-action switches)</th><td>{}</td></tr>
<tr><th class="l">regular fraction (g ≥ ξ)</th><td>{}</td></tr></table>"#,
        fmt_num(s.pl),
        fmt_num(s.curv),
        fmt_num(s.phi),
        s.n_kinks,
        percent(s.regular_fraction)
    );
    let g = m.gamma;
    let _ = write!(
        html,
        r#"<table><caption>Drift ‖Q*<sub>end</sub> − Q*<sub>start</sub>‖∞ and its bounds</caption>
<tr><th class="l">quantity</th><th>value</th><th>÷ true drift</th></tr>
<tr><th class="l">Theorem 4.4: PL/(1−γ)² + Curv/(1−γ)³ + Φ</th><td>{}</td>{}</tr>
<tr><th class="l">resolvent bound ∫(‖r′‖∞ + γL<sub>s</sub>‖P′‖<sub>W1*</sub>)/(1−γ) dτ</th><td>{}</td>{}</tr>
<tr><th class="l">exact speed integral ∫‖Q′‖∞ dτ</th><td>{}</td>{}</tr>
<tr><th class="l">true drift</th><td>{}</td><td>1×</td></tr>
<tr><th class="l">1/(1−γ), 1/(1−γ)², 1/(1−γ)³</th><td colspan="2">{} · {} · {}</td></tr></table>"#,
        fmt_num(s.theorem_bound),
        ratio_cell(s.theorem_bound, s.true_drift),
        fmt_num(s.resolvent_bound),
        ratio_cell(s.resolvent_bound, s.true_drift),
        fmt_num(s.speed_integral),
        ratio_cell(s.speed_integral, s.true_drift),
        fmt_num(s.true_drift),
        fmt_num(1.0 / (1.0 - g)),
        fmt_num((1.0 - g).powi(-2)),
        fmt_num((1.0 - g).powi(-3)),
    );
    let _ = write!(
        html,
        r#"<table><caption>Computation</caption>
<tr><th class="l">input SHA-256</th><td class="mono">{}</td></tr>
<tr><th class="l">engine</th><td class="l">{}</td></tr>
<tr><th class="l">‖·‖<sub>W1*</sub> computed</th><td class="l">{}</td></tr>
<tr><th class="l">Lipschitz scale L<sub>s</sub></th><td>{} <small>{}</small></td></tr>
<tr><th class="l">γ · S · A</th><td>{} · {} · {}</td></tr>
<tr><th class="l">interpolation · grid · refine</th><td>{} · {} · {} <small>{}</small></td></tr>
<tr><th class="l">solver</th><td class="l">{}</td></tr>
<tr><th class="l">MDP solves · factorisations</th><td>{} · {}</td></tr>
<tr><th class="l">worst Bellman residual ‖TQ−Q‖∞</th><td>{}</td></tr>
<tr><th class="l">worst relative linear residual</th><td>{}</td></tr>
<tr><th class="l">wall time</th><td>{} ms</td></tr></table></div>"#,
        escape(&m.input_sha256),
        escape(&m.engine_version),
        escape(&m.w1),
        fmt_num(m.lipschitz_scale),
        escape(&m.lipschitz_source),
        fmt_num(m.gamma),
        m.n_states,
        m.n_actions,
        or_dash(&m.interpolation),
        m.grid,
        m.refine,
        escape(&m.refine_source),
        or_dash(&m.solver.method),
        m.solver.solves,
        m.solver.factorizations,
        fmt_num(m.max_bellman_residual),
        fmt_num(m.solver.max_linear_residual),
        fmt_num(m.wall_ms),
    );
}

/// Escaped text, or a dash for an empty string (fields older certificates lack).
fn or_dash(text: &str) -> String {
    if text.is_empty() {
        "—".to_owned()
    } else {
        escape(text)
    }
}

fn percent(fraction: f64) -> String {
    if fraction.is_finite() {
        format!("{}%", fmt_num(fraction * 100.0))
    } else {
        fmt_num(fraction)
    }
}

/// Statements a reader should not have to work out from the tables.
fn findings(html: &mut String, cert: &Certificate) {
    // The engine's own findings first: it knows things the certificate's numbers do not show.
    let mut items: Vec<String> = cert
        .findings
        .iter()
        .map(|f| format!(r#"<span class="bad">Engine finding:</span> {}"#, escape(f)))
        .collect();
    let intervals: Vec<(&str, &IntervalReport)> = cert
        .segments
        .iter()
        .map(|i| ("segment", i))
        .chain(cert.prefixes.iter().map(|i| ("prefix", i)))
        .collect();
    let s = &cert.summary;
    type Pick = fn(&IntervalReport) -> f64;
    let bounds: [(&str, f64, Pick); 3] = [
        ("Theorem 4.4 bound", s.theorem_bound, |i| i.theorem_bound),
        ("resolvent bound", s.resolvent_bound, |i| i.resolvent_bound),
        ("exact speed integral", s.speed_integral, |i| {
            i.speed_integral
        }),
    ];
    let mut all_hold = true;
    for (name, whole, pick) in bounds {
        let failing: Vec<String> = intervals
            .iter()
            .filter(|(_, i)| violated(pick(i), i.true_drift))
            .map(|(kind, i)| format!("{kind} [{}, {}]", fmt_num(i.tau0), fmt_num(i.tau1)))
            .collect();
        let whole_fails = violated(whole, s.true_drift);
        if whole_fails || !failing.is_empty() {
            all_hold = false;
            let mut text = format!(
                r#"<span class="bad">The {name} is below the true drift</span> on {} of {} intervals"#,
                failing.len() + usize::from(whole_fails),
                intervals.len() + 1
            );
            if whole_fails {
                text.push_str(", including the whole path");
            }
            if let Some(first) = failing.first() {
                let _ = write!(text, " (first: {})", escape(first));
            }
            text.push_str(
                ". This contradicts the theory and points at a numerical or modelling problem.",
            );
            items.push(text);
        }
    }
    if all_hold {
        items.push(format!(
            r#"<span class="ok">All three bounds hold</span> on the whole path and on each of its {} segments and {} prefixes."#,
            cert.segments.len(),
            cert.prefixes.len()
        ));
    }
    if let (Some(thm), Some(res), Some(exact)) = (
        ratio(s.theorem_bound, s.true_drift),
        ratio(s.resolvent_bound, s.true_drift),
        ratio(s.speed_integral, s.true_drift),
    ) {
        items.push(format!(
            "Over the whole path the Theorem 4.4 bound is {}× the true drift, the resolvent bound {}× and the exact speed integral {}×: use the sharper figures for decisions.",
            fmt_num(thm),
            fmt_num(res),
            fmt_num(exact)
        ));
    } else if s.true_drift == 0.0 {
        items.push("The true drift over the whole path is 0 (the path returns to where it started, or stands still): ratios to it are not defined.".to_owned());
    }
    if cert.meta.w1 != "exact" {
        items.push(format!(
            "‖·‖<sub>W1*</sub> was computed by the {} (½·min(d<sub>max</sub>, 2)·‖ξ‖₁, App. C.2): the bounds are valid but looser than with exact transport.",
            escape(&cert.meta.w1)
        ));
    }
    let residual = cert.meta.max_bellman_residual;
    if !(residual.is_finite() && residual <= 1e-8) {
        items.push(format!(
            r#"<span class="bad">The worst Bellman residual is {}</span>: some solves are not exact and every figure below inherits their error."#,
            fmt_num(residual)
        ));
    }
    let odd = cert
        .points
        .iter()
        .filter(|p| {
            ![
                p.tau,
                p.gap,
                p.speed,
                p.speed_bound_resolvent,
                p.speed_bound_lemma,
                p.curvature,
            ]
            .iter()
            .all(|v| v.is_finite())
        })
        .count();
    if odd > 0 {
        items.push(format!(
            r#"<span class="bad">{odd} evaluation point(s) carry a non-finite value</span>; the figures leave them out."#
        ));
    }
    html.push_str(r#"<h2>Findings</h2><ul class="findings">"#);
    for item in items {
        let _ = write!(html, "<li>{item}</li>");
    }
    html.push_str("</ul>");
}

/// A figure with its caption; the caption also says how many values could not be drawn.
fn emit(html: &mut String, figure: &Figure, caption: &str) {
    let rendered = figure.render();
    let _ = write!(html, "<figure>{}<figcaption>{caption}", rendered.svg);
    if rendered.hidden > 0 {
        let _ = write!(
            html,
            " {} value(s) could not be drawn on this scale (non-finite, or ≤ 0 on a log axis) and are left out.",
            rendered.hidden
        );
    }
    html.push_str("</figcaption></figure>");
}

fn line(points: Vec<(f64, f64)>, color: &'static str, stroke: Stroke, dots: bool) -> Mark {
    Mark::Line {
        points,
        color,
        stroke,
        width: 2.0,
        dots,
    }
}

fn tau_axis(cert: &Certificate) -> Axis {
    let (t0, t1) = tau_range(cert);
    Axis::exact(t0, t1, "τ (path parameter)")
}

fn kink_rules(figure: &mut Figure, cert: &Certificate, color: &'static str) {
    for kink in &cert.kinks {
        figure.mark(Mark::VRule {
            x: kink.tau,
            color,
            stroke: Stroke::Dashed,
        });
    }
}

fn regular_bands(figure: &mut Figure, cert: &Certificate, opacity: f64) {
    for [a, b] in &cert.regular_intervals {
        figure.mark(Mark::XBand {
            x0: *a,
            x1: *b,
            color: GREEN,
            opacity,
        });
    }
}

/// ξ as given, or as the certificate records it, or else (a certificate from before ξ was
/// recorded) inferred as the smallest gap among the regular points (ξ is at most that).
fn xi_for(cert: &Certificate, options: &ReportOptions) -> Option<(f64, bool)> {
    if let Some(xi) = options.xi.or(cert.meta.xi).filter(|x| x.is_finite()) {
        return Some((xi, false));
    }
    cert.points
        .iter()
        .filter(|p| p.regular && p.gap.is_finite())
        .map(|p| p.gap)
        .min_by(f64::total_cmp)
        .map(|g| (g, true))
}

fn figure_gap(html: &mut String, cert: &Certificate, options: &ReportOptions) {
    let xi = xi_for(cert, options);
    let gaps: Vec<(f64, f64)> = cert.points.iter().map(|p| (p.tau, p.gap)).collect();
    let y_values = gaps.iter().map(|p| p.1).chain([0.0]).chain(xi.map(|x| x.0));
    let mut figure = Figure::new(
        "1 · Action gap g(τ) along the path",
        tau_axis(cert),
        Axis::fit(y_values, false, "gap g(τ)"),
    );
    regular_bands(&mut figure, cert, 0.14);
    for [a, b] in &cert.irregular_without_switch {
        figure.mark(Mark::XBand {
            x0: *a,
            x1: *b,
            color: ORANGE,
            opacity: 0.18,
        });
    }
    kink_rules(&mut figure, cert, RED);
    if let Some((value, inferred)) = xi {
        let label = if inferred {
            format!("ξ ≤ {} (inferred)", fmt_num(value))
        } else {
            format!("ξ = {}", fmt_num(value))
        };
        figure.mark(Mark::HRule {
            y: value,
            color: ORANGE,
            stroke: Stroke::Dashed,
            label: Some(label),
        });
    }
    figure.mark(line(gaps, BLUE, Stroke::Solid, true));
    figure
        .legend(
            Swatch::Line(BLUE, Stroke::Solid),
            "gap g(τ) = min over states of best − second-best Q*",
        )
        .legend(Swatch::Area(GREEN, 0.3), "regular region g ≥ ξ")
        .legend(Swatch::Area(ORANGE, 0.3), "g < ξ without a switch")
        .legend(
            Swatch::Line(RED, Stroke::Dashed),
            "kink (optimal action switches)",
        )
        .legend(Swatch::Line(ORANGE, Stroke::Dashed), "margin ξ");
    let xi_note = match xi {
        Some((_, true)) => " ξ was not recorded with this certificate; the line marks the smallest gap among regular points, an upper estimate of it.",
        _ => "",
    };
    emit(
        html,
        &figure,
        &format!(
            "The global action gap at every evaluation point. Where it drops to 0 two actions tie and the optimal policy switches (a kink, red); the green region is where the gap stays above the margin ξ, on which the first- and second-order tubes are certified; orange marks stretches below ξ where the policy nevertheless does not switch.{xi_note}"
        ),
    );
}

fn figure_speed(html: &mut String, cert: &Certificate) {
    let pick = |f: fn(&super::output::PointReport) -> f64| -> Vec<(f64, f64)> {
        cert.points.iter().map(|p| (p.tau, f(p))).collect()
    };
    let speed = pick(|p| p.speed);
    let resolvent = pick(|p| p.speed_bound_resolvent);
    let lemma = pick(|p| p.speed_bound_lemma);
    // With ‖P′‖ = 0 (only rewards move) the two bounds are equal and one line hides the other.
    let coincide = !cert.points.is_empty()
        && cert.points.iter().all(|p| {
            let (r, l) = (p.speed_bound_resolvent, p.speed_bound_lemma);
            (r - l).abs() <= 1e-12 * r.abs().max(l.abs())
        });
    let y = Axis::fit(
        speed.iter().chain(&resolvent).chain(&lemma).map(|p| p.1),
        true,
        "speed (log scale)",
    );
    let mut figure = Figure::new("2 · Speed of Q*: exact and bounds", tau_axis(cert), y);
    kink_rules(&mut figure, cert, GREY);
    figure
        .mark(line(lemma, PURPLE, Stroke::Dotted, false))
        .mark(line(resolvent, GREEN, Stroke::Dashed, false))
        .mark(line(speed, BLUE, Stroke::Solid, true));
    figure
        .legend(Swatch::Line(BLUE, Stroke::Solid), "exact v(τ) = ‖∂Q*‖∞")
        .legend(
            Swatch::Line(GREEN, Stroke::Dashed),
            "resolvent bound (‖r′‖∞ + γL‖P′‖)/(1−γ)",
        )
        .legend(
            Swatch::Line(PURPLE, Stroke::Dotted),
            "Lemma 4.2: ‖r′‖∞/(1−γ) + γL‖P′‖/(1−γ)²",
        )
        .legend(Swatch::Line(GREY, Stroke::Dashed), "kink");
    emit(
        html,
        &figure,
        &format!(
            "How fast the optimal Q-function moves at each τ (exact, by the implicit-function theorem) against the two certified speed bounds computed from the data alone. The gap between the lines is what each bound gives away; at a kink the exact speed can jump.{}",
            if coincide {
                " Here the Lemma 4.2 bound equals the resolvent bound at every point (the transitions do not move, ‖P′‖ = 0), so its line lies under the resolvent one."
            } else {
                ""
            }
        ),
    );
}

fn figure_drift(html: &mut String, cert: &Certificate) {
    let pick = |f: fn(&IntervalReport) -> f64| -> Vec<(f64, f64)> {
        cert.prefixes.iter().map(|p| (p.tau1, f(p))).collect()
    };
    let theorem = pick(|p| p.theorem_bound);
    let resolvent = pick(|p| p.resolvent_bound);
    let exact = pick(|p| p.speed_integral);
    let truth = pick(|p| p.true_drift);
    let y = Axis::fit(
        theorem
            .iter()
            .chain(&resolvent)
            .chain(&exact)
            .chain(&truth)
            .map(|p| p.1),
        true,
        "drift (log scale)",
    );
    let mut figure = Figure::new(
        "3 · Drift from the start of the path: bounds against the truth",
        Axis {
            label: "end of prefix τ".to_owned(),
            ..tau_axis(cert)
        },
        y,
    );
    kink_rules(&mut figure, cert, GREY);
    figure
        .mark(line(theorem, RED, Stroke::Solid, true))
        .mark(line(resolvent, GREEN, Stroke::Dashed, true))
        .mark(line(exact, BLUE, Stroke::Solid, true))
        .mark(line(truth, BLACK, Stroke::Dotted, true));
    figure
        .legend(Swatch::Line(RED, Stroke::Solid), "Theorem 4.4 bound")
        .legend(Swatch::Line(GREEN, Stroke::Dashed), "resolvent bound")
        .legend(Swatch::Line(BLUE, Stroke::Solid), "exact ∫v dτ")
        .legend(
            Swatch::Line(BLACK, Stroke::Dotted),
            "true drift ‖Q*(τ) − Q*(τ₀)‖∞",
        );
    emit(
        html,
        &figure,
        "For each prefix [τ₀, τ] of the path, the three certified upper bounds on how far Q* has moved, and how far it really moved. Every bound must lie on or above the dotted line; the vertical distance on this log scale is the bound's overestimation factor.",
    );
}

fn figure_tubes(html: &mut String, cert: &Certificate) {
    let mut origins: Vec<f64> = cert
        .tubes
        .iter()
        .map(|t| t.origin)
        .filter(|o| o.is_finite())
        .collect();
    origins.sort_by(f64::total_cmp);
    origins.dedup();
    let shown: Vec<f64> = if origins.len() <= MAX_TUBE_ORIGINS {
        origins.clone()
    } else {
        (0..MAX_TUBE_ORIGINS)
            .map(|i| origins[i * (origins.len() - 1) / (MAX_TUBE_ORIGINS - 1)])
            .collect()
    };
    let mut epsilons: Vec<f64> = cert.tubes.iter().map(|t| t.epsilon).collect();
    epsilons.sort_by(f64::total_cmp);
    epsilons.dedup();
    const ORDERS: [(&str, &str, &str); 3] = [
        ("first", BLUE, "first order, exact speed"),
        ("first_bound", PURPLE, "first order, speed bound"),
        ("second", ORANGE, "second order"),
    ];
    // One row per (origin, ε, order) that exists, top to bottom.
    let mut rows = Vec::new();
    for &origin in &shown {
        for &eps in &epsilons {
            for (order, color, _) in ORDERS {
                if let Some(tube) = cert.tubes.iter().find(|t| {
                    t.origin == origin && t.epsilon.total_cmp(&eps).is_eq() && t.order == order
                }) {
                    rows.push((tube, color));
                }
            }
        }
    }
    let n = rows.len().max(1) as f64;
    let ticks: Vec<(f64, String)> = rows
        .iter()
        .enumerate()
        .filter(|(_, (tube, _))| tube.order == "first")
        .map(|(i, (tube, _))| {
            (
                n - i as f64 - 0.5,
                format!("τ₀={} ε={}", fmt_num(tube.origin), fmt_num(tube.epsilon)),
            )
        })
        .collect();
    let mut y = Axis::exact(0.0, n, "");
    y.ticks = Some(ticks);
    let mut figure = Figure::new("4 · Tubes around each origin", tau_axis(cert), y);
    figure.left = 150.0;
    figure.right = 150.0;
    figure.plot_height = (rows.len() as f64 * 15.0).clamp(60.0, 900.0);
    regular_bands(&mut figure, cert, 0.08);
    kink_rules(&mut figure, cert, RED);
    let (_, t1) = tau_range(cert);
    for (i, (tube, color)) in rows.iter().enumerate() {
        let top = n - i as f64 - 0.12;
        let bottom = n - i as f64 - 0.88;
        figure.mark(Mark::Rect {
            x0: tube.lower,
            x1: tube.upper,
            y0: bottom,
            y1: top,
            color,
            opacity: 0.75,
            title: Some(format!(
                "{} tube, origin {}, ε {}: [{}, {}]",
                tube.order,
                fmt_num(tube.origin),
                fmt_num(tube.epsilon),
                fmt_num(tube.lower),
                fmt_num(tube.upper)
            )),
        });
        figure.mark(Mark::Rect {
            x0: tube.origin,
            x1: tube.origin,
            y0: bottom - 0.05,
            y1: top + 0.05,
            color: BLACK,
            opacity: 1.0,
            title: None,
        });
        figure.labels.push(Mark::Text {
            x: t1,
            y: bottom + 0.1,
            dx: 8.0,
            text: format!(
                "cov {} · eff {}",
                percent(tube.coverage),
                fmt_num(tube.efficiency)
            ),
            anchor: "start",
            size: 10.0,
        });
    }
    for (_, color, label) in ORDERS {
        figure.legend(Swatch::Area(color, 0.75), label);
    }
    figure
        .legend(Swatch::Area(GREEN, 0.15), "regular region")
        .legend(Swatch::Line(RED, Stroke::Dashed), "kink");
    let subset = if shown.len() < origins.len() {
        format!(
            " {} of the {} origins are drawn (evenly spaced); the table below lists all.",
            shown.len(),
            origins.len()
        )
    } else {
        String::new()
    };
    emit(
        html,
        &figure,
        &format!(
            "Each bar is a certified interval around an origin τ₀ (black tick) on which ‖Q*(τ) − Q*(τ₀)‖∞ ≤ ε without solving inside it: from the exact speed, from the speed bound, and with the second-order correction (never wider than the first-order tube). Coverage is the share of evaluated points inside the bar where the true deviation really stays within ε; efficiency is the bar's radius over the largest radius on which it does.{subset}"
        ),
    );
}

fn interval_rows(html: &mut String, intervals: &[IntervalReport]) {
    html.push_str(r#"<table><tr><th>τ₀</th><th>τ₁</th><th>PL</th><th>Curv</th><th>Φ</th><th>Thm 4.4</th><th>resolvent</th><th>∫v</th><th>true drift</th><th>Thm ÷ true</th><th>resolvent ÷ true</th><th>∫v ÷ true</th></tr>"#);
    for i in intervals {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>{}{}{}</tr>",
            fmt_num(i.tau0),
            fmt_num(i.tau1),
            fmt_num(i.pl),
            fmt_num(i.curv),
            fmt_num(i.phi),
            fmt_num(i.theorem_bound),
            fmt_num(i.resolvent_bound),
            fmt_num(i.speed_integral),
            fmt_num(i.true_drift),
            ratio_cell(i.theorem_bound, i.true_drift),
            ratio_cell(i.resolvent_bound, i.true_drift),
            ratio_cell(i.speed_integral, i.true_drift),
        );
    }
    html.push_str("</table>");
}

/// Long tables fold away so the figures stay in view.
fn foldable(html: &mut String, title: &str, rows: usize, body: impl FnOnce(&mut String)) {
    if rows > 20 {
        let _ = write!(html, "<details><summary>{title} ({rows} rows)</summary>");
        body(html);
        html.push_str("</details>");
    } else {
        body(html);
    }
}

fn interval_text(interval: &Option<[f64; 2]>) -> String {
    match interval {
        Some([a, b]) => format!("[{}, {}]", fmt_num(*a), fmt_num(*b)),
        None => "—".to_owned(),
    }
}

fn tables(html: &mut String, cert: &Certificate) {
    html.push_str("<h2>Kinks</h2>");
    if cert.kinks.is_empty() {
        html.push_str("<p>No optimal-action switch along the path.</p>");
    } else {
        foldable(html, "Kinks", cert.kinks.len(), |html| {
            html.push_str(r#"<table><tr><th>#</th><th>τ (tie, to 1e-9)</th><th class="l">states</th><th>action from → to</th><th>window ±ε<sub>i</sub></th><th>Φ over its window</th></tr>"#);
            for (k, kink) in cert.kinks.iter().enumerate() {
                let mut states: Vec<String> =
                    kink.states.iter().take(12).map(|s| s.to_string()).collect();
                if kink.states.len() > 12 {
                    states.push(format!("… (+{})", kink.states.len() - 12));
                }
                let _ = write!(
                    html,
                    r#"<tr><td>{}</td><td>{}</td><td class="l">{}</td><td>{} → {}</td><td>{}</td><td>{}</td></tr>"#,
                    k + 1,
                    fmt_num(kink.tau),
                    states.join(", "),
                    kink.from_action,
                    kink.to_action,
                    fmt_num(kink.window),
                    fmt_num(kink.phi)
                );
            }
            html.push_str("</table>");
        });
    }
    html.push_str("<h2>Segments</h2><p>Every segment between neighbouring knots, with its geometry, the three bounds and the true drift across it. A red ratio is a bound below the true drift.</p>");
    foldable(html, "Segments", cert.segments.len(), |html| {
        interval_rows(html, &cert.segments)
    });
    html.push_str("<h2>Prefixes</h2>");
    foldable(html, "Prefixes", cert.prefixes.len(), |html| {
        interval_rows(html, &cert.prefixes)
    });
    html.push_str("<h2>Regular intervals</h2><p>");
    let regular: Vec<String> = cert
        .regular_intervals
        .iter()
        .map(|i| interval_text(&Some(*i)))
        .collect();
    if regular.is_empty() {
        html.push_str("None: the gap is below ξ everywhere.");
    } else {
        html.push_str(&regular.join(" ∪ "));
    }
    html.push_str("</p><h2>Tubes</h2>");
    foldable(html, "Tubes", cert.tubes.len(), |html| {
        html.push_str(r#"<table><tr><th>origin τ₀</th><th>ε</th><th class="l">order</th><th>lower</th><th>upper</th><th>coverage</th><th>efficiency</th></tr>"#);
        for t in &cert.tubes {
            let _ = write!(
                html,
                r#"<tr><td>{}</td><td>{}</td><td class="l">{}</td><td>{}</td><td>{}</td><td{}>{}</td><td>{}</td></tr>"#,
                fmt_num(t.origin),
                fmt_num(t.epsilon),
                escape(&t.order),
                fmt_num(t.lower),
                fmt_num(t.upper),
                if t.coverage < 1.0 {
                    r#" class="bad""#
                } else {
                    ""
                },
                percent(t.coverage),
                fmt_num(t.efficiency),
            );
        }
        html.push_str("</table>");
    });
    html.push_str("<h2>Gap-safe regions</h2><p>Where the optimal policy provably stays the same: <em>certified</em> needs no solve inside (the tube for ε* = min(ε, (g(τ₀) − ξ)/2)); <em>verified</em> was checked at every evaluated point.</p>");
    foldable(html, "Gap-safe regions", cert.gap_safe.len(), |html| {
        html.push_str(
            "<table><tr><th>origin τ₀</th><th>ε</th><th>certified</th><th>verified</th></tr>",
        );
        for g in &cert.gap_safe {
            let _ = write!(
                html,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                fmt_num(g.origin),
                fmt_num(g.epsilon),
                interval_text(&g.certified),
                interval_text(&g.verified)
            );
        }
        html.push_str("</table>");
    });
    if let Some(e) = &cert.ellipsoid {
        let _ = write!(
            html,
            "<h2>Multi-parameter ellipsoid at τ = {}</h2><p>Hutchinson estimate of tr G: {}.</p>",
            fmt_num(e.at_tau),
            fmt_num(e.trace_hutchinson)
        );
        html.push_str(r#"<table><tr><th class="l">direction</th><th>eigenvalue</th><th>radius ε/√λ</th></tr>"#);
        for (k, name) in e.names.iter().enumerate() {
            let _ = write!(
                html,
                r#"<tr><td class="l">{}</td><td>{}</td><td>{}</td></tr>"#,
                escape(name),
                e.eigenvalues.get(k).map_or("—".to_owned(), |v| fmt_num(*v)),
                e.radii.get(k).map_or("—".to_owned(), |v| fmt_num(*v)),
            );
        }
        html.push_str("</table>");
    }
    if let Some(cone) = &cert.cone {
        let _ = write!(
            html,
            "<h2>Feasible cone</h2><p>{} active gap constraint(s).</p>",
            cone.active.len()
        );
        html.push_str(
            r#"<table><tr><th class="l">direction</th><th>first-order feasible</th></tr>"#,
        );
        for f in &cone.feasible {
            let _ = write!(
                html,
                r#"<tr><td class="l">{}</td><td>{}</td></tr>"#,
                escape(&f.direction),
                if f.ok { "yes" } else { "no" }
            );
        }
        html.push_str("</table>");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn svg_count(html: &str) -> usize {
        html.matches("<svg").count()
    }

    #[test]
    fn the_page_has_one_svg_per_figure_and_no_scripts_or_external_references() {
        let html = render(&fixture::certificate());
        // For looking at the page in a browser: HTSCHED_WRITE_REPORT=/tmp/r.html cargo test …
        if let Some(path) = std::env::var_os("HTSCHED_WRITE_REPORT") {
            std::fs::write(path, &html).expect("report written");
        }
        assert!(html.starts_with("<!DOCTYPE html>"));
        assert_eq!(svg_count(&html), 4);
        assert_eq!(html.matches("<figure>").count(), 4);
        let lower = html.to_ascii_lowercase();
        assert!(!lower.contains("<script"));
        assert!(!lower.contains("<link"));
        assert!(!lower.contains("<img"));
        assert!(!lower.contains("@import"));
        assert!(!lower.contains("url(http"));
        // The only URL is the SVG namespace, which no browser fetches.
        let urls = lower.matches("http").count();
        assert_eq!(urls, lower.matches("http://www.w3.org/2000/svg").count());
    }

    #[test]
    fn text_from_the_certificate_is_escaped() {
        let html = render(&fixture::awkward_certificate());
        assert!(!html.contains("<script>"));
        assert!(html
            .contains("&lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt; &amp; &quot;friends&quot;"));
    }

    /// Every number inside an SVG attribute must parse as a finite float.
    fn assert_finite_coordinates(html: &str) {
        let mut checked = 0;
        for attr in [
            " x=\"",
            " y=\"",
            " x1=\"",
            " x2=\"",
            " y1=\"",
            " y2=\"",
            " cx=\"",
            " cy=\"",
            " width=\"",
            " height=\"",
        ] {
            for piece in html.split(attr).skip(1) {
                let value = piece.split('"').next().unwrap();
                let v: f64 = value
                    .parse()
                    .unwrap_or_else(|_| panic!("{attr}{value} is not a number"));
                assert!(v.is_finite(), "{attr}{value}");
                checked += 1;
            }
        }
        for piece in html.split(" points=\"").skip(1) {
            for pair in piece.split('"').next().unwrap().split(' ') {
                for v in pair.split(',') {
                    let v: f64 = v.parse().unwrap_or_else(|_| panic!("bad point {pair}"));
                    assert!(v.is_finite(), "{pair}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 100, "only {checked} coordinates found");
        assert!(!html.contains("NaN\""), "NaN in an attribute");
        assert!(!html.contains("inf\""), "inf in an attribute");
    }

    #[test]
    fn coordinates_stay_finite_with_infinite_nan_and_zero_values() {
        let html = render(&fixture::awkward_certificate());
        assert_eq!(svg_count(&html), 4);
        assert_finite_coordinates(&html);
        assert!(html.contains("could not be drawn"));
        assert!(html.contains("non-finite value"));
    }

    #[test]
    fn coordinates_stay_finite_for_an_empty_certificate() {
        let mut cert = fixture::certificate();
        cert.points.clear();
        cert.kinks.clear();
        cert.segments.clear();
        cert.prefixes.clear();
        cert.tubes.clear();
        cert.regular_intervals.clear();
        cert.gap_safe.clear();
        let html = render(&cert);
        assert_eq!(svg_count(&html), 4);
        for piece in html.split("=\"").skip(1) {
            let value = piece.split('"').next().unwrap();
            assert!(!value.contains("NaN") && !value.contains("inf"), "{value}");
        }
    }

    /// Any float the engine could emit, weighted towards the awkward ones.
    fn any_value() -> impl proptest::strategy::Strategy<Value = f64> {
        use proptest::prelude::*;
        prop_oneof![
            4 => -1e3f64..1e3,
            1 => Just(0.0),
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
            1 => Just(1e-300),
            1 => Just(1e300),
        ]
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        #[test]
        fn any_numbers_give_four_figures_with_finite_coordinates(
            values in proptest::collection::vec(any_value(), 40),
        ) {
            let mut cert = fixture::certificate();
            let mut v = values.into_iter().cycle();
            let mut next = move || v.next().unwrap();
            for p in &mut cert.points {
                p.tau = next();
                p.gap = next();
                p.speed = next();
                p.speed_bound_resolvent = next();
                p.speed_bound_lemma = next();
            }
            for i in cert.prefixes.iter_mut().chain(&mut cert.segments) {
                i.tau1 = next();
                i.theorem_bound = next();
                i.true_drift = next();
            }
            for t in &mut cert.tubes {
                t.lower = next();
                t.upper = next();
                t.origin = next();
            }
            cert.kinks[0].tau = next();
            cert.regular_intervals[0] = [next(), next()];
            cert.summary.true_drift = next();
            let html = render(&cert);
            proptest::prop_assert_eq!(svg_count(&html), 4);
            for piece in html.split("=\"").skip(1) {
                let value = piece.split('"').next().unwrap();
                proptest::prop_assert!(
                    !value.contains("NaN") && !value.contains("inf"),
                    "non-finite attribute {}", value
                );
            }
        }
    }

    #[test]
    fn coordinates_stay_finite_for_a_fine_path() {
        assert_finite_coordinates(&render(&fixture::certificate()));
    }

    #[test]
    fn a_bound_below_the_true_drift_is_reported_as_a_finding() {
        let mut cert = fixture::certificate();
        cert.segments[1].resolvent_bound = 0.5 * cert.segments[1].true_drift;
        let html = render(&cert);
        assert!(
            html.contains("The resolvent bound is below the true drift</span> on 1 of 5 intervals")
        );
        assert!(html.contains("(first: segment [0.5, 1])"));
        assert!(!html.contains("All three bounds hold"));
        let html = render(&fixture::certificate());
        assert!(html.contains("All three bounds hold"));
        assert!(!html.contains("is below the true drift"));
    }

    #[test]
    fn the_summary_gives_ratios_to_the_true_drift() {
        let html = render(&fixture::certificate());
        // 800 / 0.22, 0.9 / 0.22, 0.25 / 0.22 in four significant digits.
        assert!(html.contains("<td>3636×</td>"), "theorem ratio");
        assert!(html.contains("<td>4.091×</td>"), "resolvent ratio");
        assert!(html.contains("<td>1.136×</td>"), "speed-integral ratio");
    }

    #[test]
    fn a_given_xi_is_drawn_and_a_missing_one_is_inferred_and_labelled_so() {
        let cert = fixture::certificate();
        let given = render_with(
            &cert,
            &ReportOptions {
                xi: Some(fixture::XI),
            },
        );
        assert!(given.contains("ξ = 0.01"));
        let inferred = render(&cert);
        // The smallest regular gap of the fixture is at τ = 0.625: 0.5·0.025.
        assert!(inferred.contains("ξ ≤ 0.0125 (inferred)"));
        // a certificate that records ξ needs no options
        let mut recorded = cert.clone();
        recorded.meta.xi = Some(fixture::XI);
        let html = render(&recorded);
        assert!(html.contains("ξ = 0.01") && !html.contains("(inferred)"));
    }

    #[test]
    fn coinciding_speed_bounds_are_explained_in_the_caption() {
        let mut cert = fixture::certificate();
        assert!(!render(&cert).contains("lies under the resolvent one"));
        for p in &mut cert.points {
            p.speed_bound_lemma = p.speed_bound_resolvent;
        }
        assert!(render(&cert).contains("lies under the resolvent one"));
    }

    #[test]
    fn many_tube_origins_are_thinned_in_the_figure_but_all_listed() {
        let mut cert = fixture::certificate();
        let template = cert.tubes[0].clone();
        cert.tubes = (0..40)
            .map(|i| {
                let mut t = template.clone();
                t.origin = f64::from(i) / 40.0;
                t
            })
            .collect();
        let html = render(&cert);
        assert!(html.contains("6 of the 40 origins are drawn"));
        assert!(html.contains("Tubes (40 rows)"));
    }
}
