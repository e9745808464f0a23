//! The report's figures are fit for a paper as they are: sized in inches with text of 8 pt or
//! more at that width, in a named font, legends outside the data, reference lines and boxes
//! named in the legend, the trial count stated, spreads inside their valid range, the energy
//! band labelled with its limits, readable ticks, and each title said once. Built from a
//! hand-made sweep directory (no training), so it takes a second.

use std::path::{Path, PathBuf};
use std::process::Command;

use lcrl_agents::config::AgentKind;
use lcrl_experiments::plots::RenderOptions;
use lcrl_experiments::report::data::RunData;
use lcrl_experiments::report::figures::{AgentRuns, training_curves};
use lcrl_experiments::report::{ReportOptions, write_report};
use lcrl_physics::Problem;
use lcrl_training::config::TrainConfig;

const OPTIMUM: &str = r#""optimum":{"min_heat":20.9,"trip_at_min_heat":0.0364,"min_trip":0.0165,
    "heat_at_min_trip":22.28,"multi_heat":21.06,"multi_trip":0.0221}"#;

fn write(dir: &Path, name: &str, text: &str) {
    std::fs::write(dir.join(name), text).unwrap();
}

/// A trial directory of the 8d heat cell; `k` shifts the values so trials differ.
fn heat_trial(root: &Path, agent: AgentKind, k: usize) -> PathBuf {
    let dir = root.join(format!("8d/heat/{}/trial-{k}", agent.name()));
    std::fs::create_dir_all(&dir).unwrap();
    let d = k as f64;
    write(
        &dir,
        "summary.json",
        &format!(
            r#"{{"problem":"8d","agent":"{}","objective":"heat","seed":{k},"steps":30000,
                "final_eval":{{"step":30000,"heat":21.1,"trip":0.035,"in_band":1.0}},
                "converged":true,"gap_pct":1.0,{OPTIMUM}}}"#,
            agent.name()
        ),
    );
    let surrogate = agent != AgentKind::Td3;
    let mut metrics =
        String::from("step,reward,heat,trip,energy,in_band,surrogate_error,updates_per_s,nh\n");
    for s in 1..=30 {
        let t = f64::from(s);
        // In-band fraction 1 in one trial and 0.4 in the other early on: a mean ± std band
        // that would reach past 1 if it were not clipped.
        let in_band = if s < 10 { 1.0 - 0.6 * d } else { 1.0 };
        let err = if surrogate {
            format!("{:e}", 1e-2 / t.powi(2) * (1.0 + d))
        } else {
            String::new()
        };
        metrics.push_str(&format!(
            "{},{},{},{},{},{in_band},{err},100,\n",
            s * 1000,
            -1.0 / t - 0.1 * d,
            21.0 + 1.5 / t + 0.05 * d,
            0.036 + 0.02 / t,
            19.9 - 0.1 / t,
        ));
    }
    write(&dir, "metrics.csv", &metrics);
    if agent == AgentKind::SparseLcTd3 {
        write(
            &dir,
            "config.toml",
            &TrainConfig::defaults("8d", agent).to_toml(),
        );
        let mut table = String::from("term learned exact rel.error\n1 20.03 20.03 0\n");
        for (i, c) in [0.69, 1.48, 1.55, 0.74, 0.25, 1.13, 0.90, 1.29]
            .iter()
            .enumerate()
        {
            table.push_str(&format!("a{i} {:.4} {c} 0\n", c + 0.001 * d));
        }
        write(&dir, "equation.txt", &table);
    }
    dir
}

/// A Pareto trial: its in-band points, the optimiser's front and NH over training.
fn pareto_trial(root: &Path) {
    let dir = root.join("8d/pareto/td3/trial-0");
    std::fs::create_dir_all(&dir).unwrap();
    write(
        &dir,
        "summary.json",
        r#"{"problem":"8d","agent":"td3","objective":"vector","seed":0,"steps":10,
            "final_eval":{"step":10,"heat":21.5,"trip":0.03},"converged":true}"#,
    );
    write(
        &dir,
        "metrics.csv",
        "step,reward,heat,trip,energy,in_band,surrogate_error,updates_per_s,nh\n\
         5,-0.5,21.8,0.04,20.0,0.9,,100,20\n10,-0.4,21.5,0.03,20.1,1.0,,100,30\n",
    );
    write(
        &dir,
        "front.csv",
        "heat,trip\n21.2,0.04\n21.6,0.025\n21.9,0.045\n",
    );
    write(
        &dir,
        "optimum_front.csv",
        "heat,trip\n20.9,0.036\n21.5,0.022\n22.28,0.0165\n",
    );
}

fn sweep(root: &Path) {
    for agent in [AgentKind::Td3, AgentKind::SparseLcTd3] {
        for k in 0..2 {
            heat_trial(root, agent, k);
        }
    }
    pareto_trial(root);
}

/// The value of `name="…"` in an element's text.
fn attr<'a>(element: &'a str, name: &str) -> Option<&'a str> {
    let key = format!(" {name}=\"");
    let start = element.find(&key)? + key.len();
    let len = element[start..].find('"')?;
    Some(&element[start..start + len])
}

/// Each `<text …>` element's attributes and its content.
fn texts(svg: &str) -> Vec<(String, String)> {
    svg.split("<text")
        .skip(1)
        .map(|rest| {
            let open_end = rest.find('>').unwrap();
            let body_end = rest.find("</text>").unwrap();
            (
                rest[..open_end].to_string(),
                rest[open_end + 1..body_end].trim().to_string(),
            )
        })
        .collect()
}

struct Svg {
    text: String,
    /// Pixels per point at the stated physical width.
    px_per_pt: f64,
}

fn svg(path: &Path, width_in: f64) -> Svg {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let head = &text[..text.find('>').unwrap()];
    let width = attr(head, "width").unwrap();
    let stated: f64 = width
        .strip_suffix("in")
        .unwrap_or_else(|| panic!("{}: width {width:?} is not in inches", path.display()))
        .parse()
        .unwrap();
    assert!(
        (stated - width_in).abs() < 1e-3,
        "{}: {stated} in wide",
        path.display()
    );
    let view_box: Vec<f64> = attr(head, "viewBox")
        .unwrap()
        .split(' ')
        .map(|v| v.parse().unwrap())
        .collect();
    Svg {
        text,
        px_per_pt: view_box[2] / (width_in * 72.0),
    }
}

impl Svg {
    /// Every text element: in the shipped font's family and at least 8 pt.
    fn check_text(&self, name: &str) {
        let all = texts(&self.text);
        assert!(!all.is_empty(), "{name}: no text");
        for (attrs, body) in &all {
            let family = attr(attrs, "font-family").unwrap_or_default();
            assert!(
                family.starts_with("DejaVu Sans"),
                "{name}: {body:?} in {family:?}"
            );
            let size: f64 = attr(attrs, "font-size").unwrap().parse().unwrap();
            let pt = size / self.px_per_pt;
            assert!(pt >= 8.0 - 1e-9, "{name}: {body:?} is {pt:.2} pt");
        }
    }

    fn has_text(&self, wanted: &str) -> bool {
        texts(&self.text)
            .iter()
            .any(|(_, body)| body.contains(wanted))
    }

    /// The y of the text element saying `wanted`.
    fn text_y(&self, wanted: &str) -> f64 {
        texts(&self.text)
            .iter()
            .find(|(_, body)| body.contains(wanted))
            .and_then(|(attrs, _)| attr(attrs, "y")?.parse().ok())
            .unwrap_or_else(|| panic!("no text {wanted:?}"))
    }

    /// The lowest point (largest y) of the black axis lines: the data areas end above it.
    fn axes_bottom(&self) -> f64 {
        self.text
            .split("<polyline")
            .skip(1)
            .filter(|p| attr(p, "stroke") == Some("#000000"))
            .flat_map(|p| {
                attr(p, "points")
                    .unwrap_or_default()
                    .split_whitespace()
                    .filter_map(|xy| xy.split(',').nth(1)?.parse::<f64>().ok())
                    .collect::<Vec<_>>()
            })
            .fold(f64::NEG_INFINITY, f64::max)
    }

    fn count(&self, needle: &str) -> usize {
        self.text.matches(needle).count()
    }
}

#[test]
fn report_figures_are_fit_for_a_paper() {
    let dir = tempfile::tempdir().unwrap();
    sweep(dir.path());
    let opts = ReportOptions {
        local_accuracy: None,
        ..ReportOptions::default()
    };
    let width = opts.render.width_in;
    assert_eq!((width, opts.render.dpi), (3.5, 300.0), "the defaults");
    let out = write_report(dir.path(), &opts).unwrap();
    let report = &out.dir;

    // Every figure: inches, the named font, 8 pt or more; its legend below its axes.
    let svgs: Vec<PathBuf> = out
        .files
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "svg"))
        .cloned()
        .collect();
    assert!(svgs.len() >= 5, "{svgs:?}");
    for path in &svgs {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        svg(path, width).check_text(&name);
        // The PNG has the same pixel grid and states its resolution (pHYs, pixels per metre).
        let png = path.with_extension("png");
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
        let reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!(info.width, (width * 300.0).round() as u32, "{name}");
        let dims = info.pixel_dims.expect("pHYs");
        assert!(
            (f64::from(dims.xppu) * 0.0254 - 300.0).abs() < 0.5,
            "{name}"
        );
    }

    // Training curves: one legend entry per agent and per reference, below the panels.
    let curves = svg(&report.join("curves-8d-heat.svg"), width);
    for label in ["TD3", "Sparse-LC-TD3", "reference optimum"] {
        assert!(curves.has_text(label), "curves: no legend entry {label:?}");
        assert!(
            curves.text_y(label) > curves.axes_bottom(),
            "curves: legend entry {label:?} is not below the axes"
        );
    }
    // The optimum's heat and trip lines are dashed: many short dark segments.
    assert!(
        curves.count("stroke=\"#282828\"") >= 10,
        "curves: no dashed reference lines"
    );
    assert!(curves.has_text("n = 2 trials"), "curves: the trial count");
    // The energy band, with the problem's own limits, in its own colour.
    let p = Problem::by_name("8d").unwrap();
    let band = format!(
        "band {:.2}–{:.2} MeV",
        p.energy_target - p.energy_half_width,
        p.energy_target + p.energy_half_width
    );
    assert!(curves.has_text(&band), "curves: no {band:?}");
    assert!(
        curves.text.contains("fill=\"#F0C83C\""),
        "curves: band colour"
    );
    // Steps in thousands; no figure title (the page's caption says it once).
    assert!(curves.has_text("step (×10³)"));
    assert!(!curves.text.contains("Training curves"));
    let index = std::fs::read_to_string(&out.index).unwrap();
    assert!(index.contains("Training curves: 8d, heat objective"));

    // Log axis in powers of ten; every coefficient named on its axis.
    let surrogate = svg(&report.join("surrogate-error-8d-heat.svg"), width);
    assert!(surrogate.has_text("10⁻"), "surrogate error: no 10^k labels");
    assert!(surrogate.has_text("n = 2 trials"));
    let coefficients = svg(&report.join("coefficients-8d-heat.svg"), width);
    for k in 0..8 {
        assert!(coefficients.has_text(&format!("a{k}")), "no tick a{k}");
    }
    assert!(coefficients.has_text("learned = exact"));
    assert!(coefficients.has_text("n = 2 trials"));

    // Pareto: the agent's front, the optimiser's, and the hypervolume box, each in the legend;
    // the coverage curve with the optimiser's NH.
    let pareto = svg(&report.join("pareto-8d.svg"), width);
    for label in ["TD3 (NH", "optimiser (NH", "hypervolume box", "n = 1"] {
        assert!(pareto.has_text(label), "pareto: no {label:?}");
    }
    assert!(pareto.text_y("hypervolume box") > pareto.axes_bottom());
    let coverage = svg(&report.join("curves-8d-pareto.svg"), width);
    assert!(
        coverage.has_text("optimiser NH"),
        "coverage: no optimiser NH line"
    );

    // Spreads stay in the valid range: the in-band band within [0, 1], heat and trip ≥ 0.
    let runs: Vec<RunData> = (0..2)
        .map(|k| RunData::load(&heat_trial(dir.path(), AgentKind::Td3, k)).unwrap())
        .collect();
    let agents = [AgentRuns {
        agent: "td3".into(),
        runs: runs.iter().collect(),
    }];
    let fig = training_curves("8d", "heat", &agents).unwrap();
    let panel = |title: &str| fig.panels.iter().find(|p| p.title == title).unwrap();
    let spreads = |title: &str| -> Vec<(f64, f64)> {
        panel(title).series[0]
            .points
            .iter()
            .filter_map(|p| p.spread)
            .collect()
    };
    let in_band = spreads("In band");
    assert!(in_band.iter().any(|(_, h)| *h == 1.0), "{in_band:?}");
    assert!(
        in_band.iter().all(|(l, h)| 0.0 <= *l && *h <= 1.0),
        "{in_band:?}"
    );
    for title in ["Heat load", "Trip rate"] {
        assert!(spreads(title).iter().all(|(l, _)| *l >= 0.0));
    }
}

#[test]
fn report_takes_a_width_and_a_resolution_and_refuses_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    pareto_trial(dir.path());
    let learner = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_learner"))
            .arg("report")
            .arg(dir.path())
            .args(["--no-local-accuracy"])
            .args(args)
            .output()
            .unwrap()
    };
    let ok = learner(&["--figure-width-in", "7", "--dpi", "150"]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let pareto = svg(&dir.path().join("report/pareto-8d.svg"), 7.0);
    pareto.check_text("pareto-8d.svg at 7 in");
    let png = std::fs::File::open(dir.path().join("report/pareto-8d.png")).unwrap();
    let reader = png::Decoder::new(std::io::BufReader::new(png))
        .read_info()
        .unwrap();
    assert_eq!(reader.info().width, 1050);
    // The defaults' size check, in-process: the same figure at 3.5 in and 300 dpi.
    assert_eq!(
        RenderOptions::default().width_in * RenderOptions::default().dpi,
        1050.0
    );

    for (flag, value) in [("--dpi", "5"), ("--figure-width-in", "0.2")] {
        let bad = learner(&[flag, value]);
        assert_eq!(bad.status.code(), Some(2), "{flag} {value}");
        assert!(
            String::from_utf8_lossy(&bad.stderr).contains(flag),
            "{}",
            String::from_utf8_lossy(&bad.stderr)
        );
    }
}
