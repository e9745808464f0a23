//! The report's figures, built from run directories: training curves, surrogate error,
//! Pareto fronts, learned vs exact coefficients, and the local-accuracy study. A figure
//! shows one series per agent: the mean over its trials with ± one standard deviation
//! shaded (or as error bars), or the single run as it is.

use std::collections::BTreeMap;

use lcrl_physics::Problem;

use super::data::{Coefficient, RunData};
use super::local_accuracy::LocalAccuracy;
use super::summary::{Stat, agent_label};
use crate::plots::{
    Band, Figure, Panel, Point, REFERENCE_COLOR, RefBox, RefLine, Scale, Series, Style,
};
use lcrl_training::hypervolume::pareto_front;

/// An agent's colour, the same in every figure.
pub fn agent_color(agent: &str) -> usize {
    match agent {
        "td3" => 0,
        "lc-td3" => 1,
        "sparse-lc-td3" => 2,
        _ => 4,
    }
}

/// The runs of one agent on one problem and objective.
pub struct AgentRuns<'a> {
    pub agent: String,
    pub runs: Vec<&'a RunData>,
}

/// Mean ± std over runs (sample std; no spread for one run) of `value(run)` sequences keyed
/// by x, at each x some run has.
fn aggregate(per_run: Vec<Vec<(f64, f64)>>) -> Vec<Point> {
    let mut by_x: BTreeMap<u64, (f64, Vec<f64>)> = BTreeMap::new();
    for series in per_run {
        for (x, y) in series {
            by_x.entry(x.to_bits()).or_insert((x, Vec::new())).1.push(y);
        }
    }
    let mut points: Vec<Point> = by_x
        .into_values()
        .map(|(x, ys)| {
            let s = Stat::of(ys);
            if s.std.is_finite() {
                Point::with_spread(x, s.mean, s.mean - s.std, s.mean + s.std)
            } else {
                Point::new(x, s.mean)
            }
        })
        .collect();
    points.sort_by(|a, b| a.x.total_cmp(&b.x));
    points
}

fn title(problem: &str, objective: &str) -> String {
    format!("{problem}, {objective} objective")
}

/// Clamps each spread into `[lo, hi]`, the quantity's valid range (a fraction cannot exceed
/// one, a heat load cannot be negative, however wide the ± std).
fn clip(points: Vec<Point>, lo: f64, hi: f64) -> Vec<Point> {
    points
        .into_iter()
        .map(|p| Point {
            spread: p.spread.map(|(l, h)| (l.clamp(lo, hi), h.clamp(lo, hi))),
            ..p
        })
        .collect()
}

/// On a log axis a spread's low end must stay positive: at least a thousandth of the mean.
fn clip_log(points: Vec<Point>) -> Vec<Point> {
    points
        .into_iter()
        .map(|p| Point {
            spread: p.spread.map(|(l, h)| (l.max(p.y * 1e-3), h)),
            ..p
        })
        .collect()
}

/// "mean ± std, n = 3 trials per agent" (or each agent's n where they differ).
pub fn trials_note(counts: &[(String, usize)]) -> String {
    let Some((_, first)) = counts.first() else {
        return String::new();
    };
    if counts.iter().all(|(_, n)| n == first) {
        match (*first, counts.len()) {
            (1, 1) => "one trial (n = 1), no spread".into(),
            (1, _) => "one trial per agent (n = 1), no spread".into(),
            (n, 1) => format!("mean ± std, n = {n} trials"),
            (n, _) => format!("mean ± std, n = {n} trials per agent"),
        }
    } else {
        let each: Vec<String> = counts
            .iter()
            .map(|(a, n)| format!("{} n = {n}", agent_label(a)))
            .collect();
        format!("mean ± std over trials: {}", each.join(", "))
    }
}

fn counts(agents: &[AgentRuns<'_>]) -> Vec<(String, usize)> {
    agents
        .iter()
        .map(|a| (a.agent.clone(), a.runs.len()))
        .collect()
}

/// A number with two significant digits of `scale` after the point (no trailing zeros).
fn limit(v: f64, scale: f64) -> String {
    let decimals = (1 - scale.abs().log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// The energy band of a problem, labelled with its limits.
pub fn energy_band(problem: &str) -> Option<Band> {
    let p = Problem::by_name(problem).ok()?;
    let (lo, hi) = (
        p.energy_target - p.energy_half_width,
        p.energy_target + p.energy_half_width,
    );
    Some(Band {
        label: format!(
            "band {}–{} MeV",
            limit(lo, p.energy_half_width),
            limit(hi, p.energy_half_width)
        ),
        low: lo,
        high: hi,
    })
}

/// The reference optimum's (heat, trip) for a trained objective, from the runs' summaries.
fn optimum_for(objective: &str, agents: &[AgentRuns<'_>]) -> Option<(f64, f64)> {
    let o = agents
        .iter()
        .flat_map(|a| &a.runs)
        .find_map(|r| r.summary.as_ref()?.optimum.clone())?;
    match objective {
        "heat" => Some((o.min_heat, o.trip_at_min_heat)),
        "trip" => Some((o.heat_at_min_trip, o.min_trip)),
        "multi" => Some((o.multi_heat, o.multi_trip)),
        _ => None,
    }
}

pub const OPTIMUM_LABEL: &str = "reference optimum";

/// Training curves: reward, heat and trip (with the reference optimum's), energy (with the
/// band), in-band fraction, and NH (with the optimiser's) when the runs log it.
pub fn training_curves(problem: &str, objective: &str, agents: &[AgentRuns<'_>]) -> Option<Figure> {
    let optimum = optimum_for(objective, agents);
    let optimiser_nh = agents
        .iter()
        .flat_map(|a| &a.runs)
        .find_map(|r| r.optimum_nh());
    let reference = |v: Option<f64>, label: String| -> Vec<RefLine> {
        v.filter(|v| v.is_finite())
            .map(|y| RefLine { label, y })
            .into_iter()
            .collect()
    };
    // (metrics column, panel title, y label, valid range, band, reference lines)
    type Spec = (
        &'static str,
        &'static str,
        &'static str,
        (f64, f64),
        Option<Band>,
        Vec<RefLine>,
    );
    let inf = f64::INFINITY;
    let specs: Vec<Spec> = vec![
        ("reward", "Reward", "mean reward", (-inf, inf), None, vec![]),
        (
            "heat",
            "Heat load",
            "heat (W)",
            (0.0, inf),
            None,
            reference(optimum.map(|o| o.0), OPTIMUM_LABEL.into()),
        ),
        (
            "trip",
            "Trip rate",
            "trip (/h)",
            (0.0, inf),
            None,
            reference(optimum.map(|o| o.1), OPTIMUM_LABEL.into()),
        ),
        (
            "energy",
            "Energy gain",
            "energy (MeV)",
            (-inf, inf),
            energy_band(problem),
            vec![],
        ),
        ("in_band", "In band", "fraction", (0.0, 1.0), None, vec![]),
        (
            "nh",
            "Pareto coverage",
            "NH",
            (0.0, 100.0),
            None,
            reference(
                optimiser_nh,
                format!("optimiser NH {:.1}", optimiser_nh.unwrap_or(f64::NAN)),
            ),
        ),
    ];
    let panels: Vec<Panel> = specs
        .into_iter()
        .map(
            |(column, name, y_label, (lo, hi), y_band, ref_lines)| Panel {
                title: name.into(),
                x_label: "step".into(),
                y_label: y_label.into(),
                series: agents
                    .iter()
                    .map(|a| Series {
                        label: agent_label(&a.agent),
                        style: Style::Line,
                        color: agent_color(&a.agent),
                        points: clip(
                            aggregate(
                                a.runs
                                    .iter()
                                    .filter_map(|r| r.metrics.as_ref())
                                    .map(|m| m.series(column))
                                    .collect(),
                            ),
                            lo,
                            hi,
                        ),
                    })
                    .collect(),
                y_band,
                ref_lines,
                ..Panel::default()
            },
        )
        .filter(Panel::has_data)
        .collect();
    (!panels.is_empty()).then(|| {
        let mut fig = Figure::new(
            format!("Training curves: {}", title(problem, objective)),
            panels,
            2,
        )
        .with_note(trials_note(&counts(agents)));
        fig.aspect = 0.85;
        fig
    })
}

/// The surrogate's relative error on the evaluation configurations over training.
pub fn surrogate_error(problem: &str, objective: &str, agents: &[AgentRuns<'_>]) -> Option<Figure> {
    let with: Vec<(String, usize)> = counts(agents);
    let series: Vec<Series> = agents
        .iter()
        .map(|a| Series {
            label: agent_label(&a.agent),
            style: Style::Line,
            color: agent_color(&a.agent),
            points: clip_log(aggregate(
                a.runs
                    .iter()
                    .filter_map(|r| r.metrics.as_ref())
                    .map(|m| m.series("surrogate_error"))
                    .collect(),
            )),
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    let shown: Vec<(String, usize)> = with
        .into_iter()
        .filter(|(a, _)| series.iter().any(|s| s.label == agent_label(a)))
        .collect();
    let panel = Panel {
        title: String::new(),
        x_label: "step".into(),
        y_label: "relative error |Ô − E| / |E|".into(),
        y_scale: Scale::Log,
        series,
        ..Panel::default()
    };
    panel.has_data().then(|| {
        let mut fig = Figure::new(
            format!("Surrogate error: {}", title(problem, objective)),
            vec![panel],
            1,
        )
        .with_note(trials_note(&shown));
        fig.aspect = 0.6;
        fig
    })
}

/// The run whose NH is the median of its agent's runs (the representative front).
fn median_nh_run<'a>(runs: &[&'a RunData]) -> Option<(&'a RunData, f64)> {
    let mut with_nh: Vec<(&RunData, f64)> =
        runs.iter().filter_map(|r| Some((*r, r.nh()?))).collect();
    with_nh.sort_by(|a, b| a.1.total_cmp(&b.1));
    with_nh.get(with_nh.len().saturating_sub(1) / 2).copied()
}

/// Each agent's in-band configurations and Pareto front (its median-NH trial) against the
/// reference optimiser's front.
pub fn pareto_fronts(problem: &str, agents: &[AgentRuns<'_>]) -> Option<Figure> {
    let mut series = Vec::new();
    for a in agents {
        let Some((run, nh)) = median_nh_run(&a.runs) else {
            continue;
        };
        let points = run.front.as_deref().unwrap_or_default();
        let color = agent_color(&a.agent);
        series.push(Series {
            label: String::new(),
            style: Style::Markers,
            color,
            points: points.iter().map(|p| Point::new(p[0], p[1])).collect(),
        });
        let which = if a.runs.len() > 1 {
            "median trial, "
        } else {
            ""
        };
        series.push(Series {
            label: format!("{} ({which}NH {nh:.2})", agent_label(&a.agent)),
            style: Style::Front,
            color,
            points: pareto_front(points)
                .iter()
                .map(|p| Point::new(p[0], p[1]))
                .collect(),
        });
    }
    let optimum = agents
        .iter()
        .flat_map(|a| &a.runs)
        .find_map(|r| Some((r.optimum_front.as_deref()?, r.optimum_nh())));
    if let Some((front, nh)) = optimum {
        series.push(Series {
            label: match nh {
                Some(nh) => format!("optimiser (NH {nh:.2})"),
                None => "optimiser".into(),
            },
            style: Style::Front,
            color: REFERENCE_COLOR,
            points: pareto_front(front)
                .iter()
                .map(|p| Point::new(p[0], p[1]))
                .collect(),
        });
    }
    let ref_boxes = Problem::by_name(problem)
        .ok()
        .map(|p| RefBox {
            label: "hypervolume box".into(),
            x: (p.hv_ideal[0], p.hv_ref[0]),
            y: (p.hv_ideal[1], p.hv_ref[1]),
        })
        .into_iter()
        .collect();
    let panel = Panel {
        title: String::new(),
        x_label: "heat (W)".into(),
        y_label: "trip (/h)".into(),
        series,
        ref_boxes,
        ..Panel::default()
    };
    let n = counts(agents);
    let note = match n.first() {
        Some((_, k)) if n.iter().all(|(_, m)| m == k) => {
            format!("dots: in-band configurations; median-NH trial of n = {k} per agent")
        }
        _ => format!(
            "dots: in-band configurations; median-NH trial ({})",
            n.iter()
                .map(|(a, k)| format!("{} n = {k}", agent_label(a)))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    panel
        .has_data()
        .then(|| Figure::new(format!("Pareto fronts: {problem}"), vec![panel], 1).with_note(note))
}

/// Sparse-LC-TD3's learned coefficients against the exact model's (mean ± std over trials),
/// the intercept left out of the axes (it is tens to thousands of MeV, the coefficients about
/// one) and named in the title instead.
pub fn coefficients(problem: &str, objective: &str, agents: &[AgentRuns<'_>]) -> Option<Figure> {
    let a = agents.iter().find(|a| a.agent == "sparse-lc-td3")?;
    let tables: Vec<&Vec<Coefficient>> = a
        .runs
        .iter()
        .filter_map(|r| r.coefficients.as_ref())
        .collect();
    let first = tables.first()?;
    let terms: Vec<(String, Option<f64>)> =
        first.iter().map(|c| (c.term.clone(), c.exact)).collect();
    let learned = |term: &str| {
        Stat::of(
            tables
                .iter()
                .filter_map(|t| t.iter().find(|c| c.term == term).map(|c| c.learned)),
        )
    };
    let point = |x: f64, s: Stat| {
        if s.std.is_finite() {
            Point::with_spread(x, s.mean, s.mean - s.std, s.mean + s.std)
        } else {
            Point::new(x, s.mean)
        }
    };
    let intercept = terms.iter().find(|(t, _)| t == "1");
    let others: Vec<&(String, Option<f64>)> = terms.iter().filter(|(t, _)| t != "1").collect();
    let scatter = Series {
        label: "learned".into(),
        style: Style::Markers,
        color: agent_color(&a.agent),
        points: others
            .iter()
            .map(|(t, exact)| point(exact.unwrap_or(0.0), learned(t)))
            .collect(),
    };
    let by_term_learned = Series {
        label: "learned".into(),
        style: Style::Markers,
        color: agent_color(&a.agent),
        points: others
            .iter()
            .enumerate()
            .map(|(k, (t, _))| point(k as f64, learned(t)))
            .collect(),
    };
    let by_term_exact = Series {
        label: "exact model".into(),
        style: Style::OpenMarkers,
        color: REFERENCE_COLOR,
        points: others
            .iter()
            .enumerate()
            .filter_map(|(k, (_, e))| e.map(|e| Point::new(k as f64, e)))
            .collect(),
    };
    let header = match intercept {
        Some((_, Some(exact))) => format!(
            "Learned energy model: {} (intercept {:.3} learned, {exact:.3} exact, MeV)",
            title(problem, objective),
            learned("1").mean
        ),
        _ => format!("Learned energy model: {}", title(problem, objective)),
    };
    let panels = vec![
        Panel {
            title: "Learned vs exact".into(),
            x_label: "exact (MeV)".into(),
            y_label: "learned (MeV)".into(),
            series: vec![scatter],
            diagonal: Some("learned = exact".into()),
            ..Panel::default()
        },
        Panel {
            title: "By term".into(),
            x_label: "term".into(),
            y_label: "coefficient (MeV)".into(),
            series: vec![by_term_exact, by_term_learned],
            x_tick_names: others.iter().map(|(t, _)| t.clone()).collect(),
            ..Panel::default()
        },
    ];
    // One column: the by-term panel then has the width to name every term (a0, a1, …).
    let mut fig = Figure::new(header, panels, 1).with_note(format!(
        "Sparse-LC-TD3, {}",
        trials_note(&[(a.agent.clone(), tables.len())])
    ));
    fig.aspect = 0.55;
    Some(fig)
}

/// The local-accuracy study: critic and surrogate relative errors against δ, per agent
/// (one run: mean ± std over samples; several: mean of the runs' means ± std over runs).
pub fn local_accuracy(
    problem: &str,
    objective: &str,
    studies: &[(String, Vec<&LocalAccuracy>)],
) -> Option<Figure> {
    let series_of = |critic: bool| -> Vec<Series> {
        studies
            .iter()
            .map(|(agent, runs)| {
                let mut per_delta: BTreeMap<u64, (f64, Vec<f64>, f64)> = BTreeMap::new();
                for study in runs {
                    for p in &study.points {
                        let (m, s) = if critic {
                            (p.critic_mean, p.critic_std)
                        } else {
                            (p.surrogate_mean, p.surrogate_std)
                        };
                        let e =
                            per_delta
                                .entry(p.delta.to_bits())
                                .or_insert((p.delta, Vec::new(), s));
                        e.1.push(m);
                    }
                }
                let points = per_delta
                    .into_values()
                    .filter_map(|(delta, means, sample_std)| {
                        let s = Stat::of(means);
                        if !s.mean.is_finite() {
                            return None;
                        }
                        let spread = if s.n > 1 { s.std } else { sample_std };
                        // On a log axis the lower end must stay positive.
                        let low = (s.mean - spread).max(s.mean * 1e-3);
                        Some(Point::with_spread(delta, s.mean, low, s.mean + spread))
                    })
                    .collect();
                Series {
                    label: agent_label(agent),
                    style: Style::Line,
                    color: agent_color(agent),
                    points,
                }
            })
            .filter(|s| !s.points.is_empty())
            .collect()
    };
    let panel = |name: &str, critic: bool| Panel {
        title: name.into(),
        x_label: "distance δ".into(),
        y_label: "relative error".into(),
        x_scale: Scale::Log,
        y_scale: Scale::Log,
        series: series_of(critic),
        ..Panel::default()
    };
    let panels: Vec<Panel> = [panel("Critic", true), panel("Surrogate", false)]
        .into_iter()
        .filter(Panel::has_data)
        .collect();
    let n: Vec<(String, usize)> = studies.iter().map(|(a, r)| (a.clone(), r.len())).collect();
    let note = if n.iter().all(|(_, k)| *k == 1) {
        format!(
            "mean ± std over sampled actions, {}",
            trials_note(&n).replace(", no spread", "")
        )
    } else {
        format!("{} (of the per-trial means)", trials_note(&n))
    };
    // One column: at a single column's width, side by side would leave the δ axis room for
    // only two powers of ten.
    (!panels.is_empty()).then(|| {
        let mut fig = Figure::new(
            format!("Local accuracy: {}", title(problem, objective)),
            panels,
            1,
        )
        .with_note(note);
        fig.aspect = 0.55;
        fig
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aggregate_gives_mean_and_sample_std_per_step() {
        let pts = aggregate(vec![
            vec![(100.0, 1.0), (200.0, 3.0)],
            vec![(100.0, 3.0), (200.0, 5.0), (300.0, 7.0)],
        ]);
        assert_eq!(pts.len(), 3);
        // Step 100: values 1 and 3 → mean 2, sample std √2.
        assert_eq!(pts[0].x, 100.0);
        assert!((pts[0].y - 2.0).abs() < 1e-12);
        let (lo, hi) = pts[0].spread.unwrap();
        assert!((hi - lo - 2.0 * 2f64.sqrt()).abs() < 1e-12);
        // Step 300: one run only, no spread.
        assert_eq!((pts[2].y, pts[2].spread), (7.0, None));
    }
}
