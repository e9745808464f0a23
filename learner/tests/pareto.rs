//! Learning test of issue 6: a short `pareto` run on 8d (serial, one seed) trains a
//! conditional multi-objective agent whose in-band front has a positive normalised
//! hypervolume, and writes the fronts and NH into its run directory.

use lcrl_agents::config::AgentKind;
use lcrl_experiments::report::{ReportOptions, write_report};
use lcrl_physics::Problem;
use lcrl_training::config::{TrainConfig, parse_objective};
use lcrl_training::hypervolume::{normalised_hypervolume, pareto_front};
use lcrl_training::run::LogProgress;
use lcrl_training::train::train_serial;

/// Rows of a CSV file as maps from column name to value.
fn read_csv(path: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| {
            l.split(',')
                .map(|x| {
                    if x.is_empty() {
                        f64::NAN
                    } else {
                        x.parse().expect("number")
                    }
                })
                .collect()
        })
        .collect();
    (header, rows)
}

fn pareto_run(agent: AgentKind, steps: u64) {
    let mut cfg = TrainConfig::defaults("8d", agent);
    cfg.objective = parse_objective("pareto").expect("pareto is an objective");
    cfg.steps = steps;
    cfg.seed = 1;
    cfg.eval.every = 1000;
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("run");
    let t = std::time::Instant::now();
    let summary = train_serial(&cfg, &out, &mut LogProgress)
        .unwrap_or_else(|e| panic!("{}: {e}", agent.name()));
    let problem = Problem::by_name("8d").expect("8d");
    let nh = summary.nh.expect("pareto runs report NH");
    let optimum_nh = summary.optimum_nh.expect("and the optimiser's");
    eprintln!(
        "{} pareto 8d, {steps} steps: NH {nh:.3} (optimiser {optimum_nh:.3}), {:.0}% of \
         preferences in band, {:.1} s",
        agent.name(),
        100.0 * summary.final_eval.in_band,
        t.elapsed().as_secs_f64()
    );
    assert_eq!(summary.objective, "pareto");
    assert!(nh > 0.0, "{}: NH {nh}", agent.name());
    assert!(
        nh <= optimum_nh + 1.0,
        "NH {nh} beats the optimiser's {optimum_nh}"
    );

    // front.csv: the in-band points; recomputing the front and NH from the file agrees.
    let (header, rows) = read_csv(&out.join("front.csv"));
    assert_eq!(header, ["heat", "trip", "u", "on_front"]);
    let points: Vec<[f64; 2]> = rows.iter().map(|r| [r[0], r[1]]).collect();
    let front = pareto_front(&points);
    let flagged: Vec<[f64; 2]> = rows
        .iter()
        .filter(|r| r[3] == 1.0)
        .map(|r| [r[0], r[1]])
        .collect();
    assert_eq!(pareto_front(&flagged), front, "on_front marks the front");
    assert!(rows.iter().all(|r| (0.0..=1.0).contains(&r[2])));
    let recomputed = normalised_hypervolume(&front, problem.hv_ref, problem.hv_ideal);
    assert!((recomputed - nh).abs() < 1e-9, "{recomputed} vs {nh}");
    assert!(
        (rows.len() as f64 - 500.0 * summary.final_eval.in_band).abs() < 0.5,
        "{} in-band rows",
        rows.len()
    );

    let (header, rows) = read_csv(&out.join("optimum_front.csv"));
    assert_eq!(header, ["heat", "trip", "energy"]);
    let opt: Vec<[f64; 2]> = rows.iter().map(|r| [r[0], r[1]]).collect();
    let recomputed = normalised_hypervolume(&opt, problem.hv_ref, problem.hv_ideal);
    assert!((recomputed - optimum_nh).abs() < 1e-9);

    // metrics.csv: the usual columns first, then one NH per evaluation; the last is the
    // summary's.
    let (header, rows) = read_csv(&out.join("metrics.csv"));
    assert_eq!(
        header,
        [
            "step",
            "reward",
            "heat",
            "trip",
            "energy",
            "in_band",
            "surrogate_error",
            "updates_per_s",
            "nh"
        ]
    );
    assert_eq!(rows.len() as u64, steps.div_ceil(1000));
    let last = rows.last().expect("evaluations");
    assert!((last[8] - nh).abs() < 1e-5, "{} vs {nh}", last[8]);

    // The run's report: the front against the optimiser's, and the curves, as non-empty
    // PNG and SVG files, and an index.html that shows them.
    let report = write_report(&out, &ReportOptions::default())
        .unwrap_or_else(|e| panic!("report of the {} run: {e}", agent.name()));
    for name in ["pareto-8d", "curves-8d-pareto"] {
        for ext in ["png", "svg"] {
            let path = report.dir.join(format!("{name}.{ext}"));
            let len = std::fs::metadata(&path)
                .unwrap_or_else(|e| {
                    panic!("{}: {e}; report wrote {:?}", path.display(), report.files)
                })
                .len();
            assert!(len > 1000, "{} has only {len} bytes", path.display());
        }
    }
    let index = std::fs::read_to_string(&report.index).expect("index.html");
    assert!(
        index.contains("pareto-8d.png"),
        "index.html does not show the front"
    );
}

#[test]
fn td3_pareto_front_on_8d_has_positive_nh() {
    pareto_run(AgentKind::Td3, 3000);
}

#[test]
fn sparse_lc_td3_pareto_front_on_8d_has_positive_nh() {
    pareto_run(AgentKind::SparseLcTd3, 3000);
}

#[test]
fn lc_td3_pareto_front_on_8d_has_positive_nh() {
    pareto_run(AgentKind::LcTd3, 3000);
}
