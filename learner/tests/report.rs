//! The experiment commands end to end, through the real binary: `learner hv`, a tiny
//! `learner sweep` with resume, `learner summarize`, and `learner report` on a run and on a
//! sweep.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use lcrl_agents::config::AgentKind;
use lcrl_experiments::report::summary::SweepSummary;
use lcrl_experiments::sweep::{SweepPlan, TrialStatus, run_sweep};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the learner binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A PNG signature and more than a blank header's worth of bytes.
fn assert_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        bytes.len() > 2000,
        "{} is {} bytes",
        path.display(),
        bytes.len()
    );
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
}

fn assert_svg(path: &Path) {
    let s = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        s.starts_with("<svg") && s.trim_end().ends_with("</svg>"),
        "{}",
        path.display()
    );
    assert!(s.len() > 2000, "{} is {} bytes", path.display(), s.len());
}

#[test]
fn hv_of_a_hand_made_front_with_clipping() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("front.csv");
    // Box [0, 10]²: a staircase (2,8), (5,4), (9,1); (6,6) is dominated; (-5,9) lies beyond the
    // ideal heat and counts as (0,9); (-1,12) and (12,0.5) clip onto the box's far edges and
    // add nothing. By hand, sweeping in heat: (0,9) adds 10·1, (2,8) 8·1, (5,4) 5·4,
    // (9,1) 1·3: 41 of 100.
    std::fs::write(
        &csv,
        "label,trip,heat\na,8,2\nb,4,5\nc,1,9\nd,6,6\ne,9,-5\nf,12,-1\ng,0.5,12\nb,4,5\n",
    )
    .unwrap();
    let out = learner(&[
        "hv",
        "--ref",
        "10,10",
        "--ideal",
        "0,0",
        csv.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let nh: f64 = text(&out.stdout).trim().parse().unwrap();
    assert!((nh - 41.0).abs() < 1e-9, "{nh}");

    // The 8d box from --problem: a point at the ideal point covers all of it.
    std::fs::write(&csv, "heat,trip\n20.9,0.015\n").unwrap();
    let out = learner(&["hv", "--problem", "8d", csv.to_str().unwrap()]);
    assert_eq!(
        text(&out.stdout).trim(),
        "100.0000",
        "{}",
        text(&out.stderr)
    );

    // Bad rows name the file and line; a bad box is refused. Both are the user's (status 2).
    std::fs::write(&csv, "heat,trip\n21,0.02\n21,x\n").unwrap();
    let out = learner(&["hv", "--problem", "8d", csv.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("front.csv:3"),
        "{}",
        text(&out.stderr)
    );
    let out = learner(&[
        "hv",
        "--ref",
        "0,0",
        "--ideal",
        "1,1",
        csv.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let out = learner(&["hv", "--help"]);
    assert!(
        text(&out.stdout).contains("usual\nconvention"),
        "{}",
        text(&out.stdout)
    );
}

fn summary_rows(csv: &str) -> Vec<Vec<String>> {
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn sweep_resumes_summarizes_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    let out_s = out.to_str().unwrap();
    let args = [
        "sweep",
        "--problems",
        "8d",
        "--agents",
        "sparse-lc-td3",
        "--objectives",
        "heat",
        "--trials",
        "2",
        "--steps",
        "600",
        "--jobs",
        "2",
        "--seed-base",
        "5",
        "--out",
        out_s,
    ];
    let first = learner(&args);
    assert!(first.status.success(), "{}", text(&first.stderr));
    let trial = |k: usize| out.join(format!("8d/heat/sparse-lc-td3/trial-{k}"));
    let printed = text(&first.stderr);
    for k in 0..2 {
        let s = json(&trial(k).join("summary.json"));
        assert_eq!(s["seed"], 5 + k as u64);
        assert_eq!(s["steps"], 600);
        assert!(trial(k).join("train.log").is_file());
        // Each trial's result is printed as it finishes, from its own summary.
        let gap = s["gap_pct"].as_f64().expect("a CEBAF trial's gap");
        let line = printed
            .lines()
            .find(|l| l.contains(&format!("trial-{k}: finished in")))
            .unwrap_or_else(|| panic!("no line for trial {k}:\n{printed}"));
        assert!(
            line.contains(&format!(": {gap:.2} % above the optimum's heat")),
            "{line}"
        );
    }

    // The summary's row: the mean of the two trials' final heat, computed here from their
    // summaries, and their convergence share.
    let heats: Vec<f64> = (0..2)
        .map(|k| {
            json(&trial(k).join("summary.json"))["final_eval"]["heat"]
                .as_f64()
                .unwrap()
        })
        .collect();
    let converged = (0..2)
        .filter(|&k| json(&trial(k).join("summary.json"))["converged"] == true)
        .count();
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let rows = summary_rows(&csv);
    assert_eq!(rows.len(), 1, "{csv}");
    let header: Vec<&str> = SweepSummary::CSV_HEADER.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let row = &rows[0];
    assert_eq!(&row[..5], ["8d", "heat", "sparse-lc-td3", "2", "0"]);
    let mean: f64 = row[col("heat_mean")].parse().unwrap();
    assert!((mean - (heats[0] + heats[1]) / 2.0).abs() < 1e-9);
    let pct: f64 = row[col("converged_pct")].parse().unwrap();
    assert_eq!(pct, 50.0 * converged as f64);
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("| heat | Sparse-LC-TD3 |"), "{md}");

    // Resume: nothing new to run; the finished trials are left as they were.
    let stamp = |k: usize| {
        std::fs::metadata(trial(k).join("summary.json"))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = [stamp(0), stamp(1)];
    let again = learner(&args);
    assert!(again.status.success(), "{}", text(&again.stderr));
    assert!(
        text(&again.stdout).contains("0 run now, 2 done before"),
        "{}",
        text(&again.stdout)
    );
    assert_eq!([stamp(0), stamp(1)], before);

    // A trial directory without summary.json is run again from scratch.
    std::fs::remove_file(trial(1).join("summary.json")).unwrap();
    std::fs::write(trial(1).join("leftover"), "x").unwrap();
    let resumed = learner(&args);
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    assert!(text(&resumed.stdout).contains("1 run now, 1 done before"));
    assert!(trial(1).join("summary.json").is_file());
    assert!(!trial(1).join("leftover").exists());
    assert_eq!(stamp(0), before[0]);

    // Resuming with other settings is refused before anything runs.
    let mut other = args.to_vec();
    other[10] = "700";
    let refused = learner(&other);
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        text(&refused.stderr).contains("--steps"),
        "{}",
        text(&refused.stderr)
    );

    // summarize rebuilds the same tables from the directories alone.
    std::fs::remove_file(out.join("summary.csv")).unwrap();
    std::fs::remove_file(out.join("summary.md")).unwrap();
    let s = learner(&["summarize", out_s]);
    assert!(s.status.success(), "{}", text(&s.stderr));
    assert!(text(&s.stdout).contains("| heat | Sparse-LC-TD3 |"));
    let rebuilt = summary_rows(&std::fs::read_to_string(out.join("summary.csv")).unwrap());
    assert_eq!(rebuilt.len(), 1);
    assert_eq!(&rebuilt[0][..5], &row[..5]);

    // The sweep's report: curves over both trials, the coefficients, the local accuracy.
    let r = learner(&["report", out_s]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    let report = out.join("report");
    for stem in [
        "curves-8d-heat",
        "coefficients-8d-heat",
        "local-accuracy-8d-heat",
    ] {
        assert_png(&report.join(format!("{stem}.png")));
        assert_svg(&report.join(format!("{stem}.svg")));
    }
    let index = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(index.contains("curves-8d-heat.svg") && index.contains("Sparse-LC-TD3"));
    // No path of this machine in the page (its source, the equation file): it reads the
    // same moved or published.
    let here = dir.path().canonicalize().unwrap();
    for p in [dir.path().to_path_buf(), here] {
        assert!(
            !index.contains(&*p.to_string_lossy()),
            "{} in index.html",
            p.display()
        );
    }
    assert!(
        index.contains("8d/heat/sparse-lc-td3/trial-0/equation.txt"),
        "the equation file, relative to the sweep"
    );
    // The coefficients' panels are stacked in one column, and the caption says so.
    assert!(index.contains("(top: learned against exact") && !index.contains("(left: "));
}

#[test]
fn report_of_a_single_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let t = learner(&[
        "train",
        "--serial",
        "--problem",
        "8d",
        "--agent",
        "lc-td3",
        "--steps",
        "600",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(t.status.success(), "{}", text(&t.stderr));
    let report_dir = dir.path().join("out");
    let r = learner(&[
        "report",
        run.to_str().unwrap(),
        "--out",
        report_dir.to_str().unwrap(),
        "--samples",
        "4",
    ]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    for stem in [
        "curves-8d-heat",
        "surrogate-error-8d-heat",
        "local-accuracy-8d-heat",
    ] {
        assert_png(&report_dir.join(format!("{stem}.png")));
        assert_svg(&report_dir.join(format!("{stem}.svg")));
    }
    // The study's table: one row per δ (12, log-spaced over [0.05, 5]), errors present.
    let csv = std::fs::read_to_string(report_dir.join("local-accuracy-8d-heat.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 12);
    let delta = |r: &Vec<&str>| r[2].parse::<f64>().unwrap();
    assert!((delta(&rows[0]) - 0.05).abs() < 1e-9 && (delta(&rows[11]) - 5.0).abs() < 1e-9);
    for r in &rows {
        assert!(r[3].parse::<f64>().unwrap() >= 0.0, "critic error {r:?}");
        assert!(r[5].parse::<f64>().unwrap() >= 0.0, "surrogate error {r:?}");
    }
    let index = std::fs::read_to_string(report_dir.join("index.html")).unwrap();
    assert!(index.contains("LC-TD3") && index.contains("local-accuracy-8d-heat.svg"));

    // Not a run and not a sweep: the user's error.
    let bad = learner(&["report", dir.path().join("nothing").to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(2), "{}", text(&bad.stderr));
}

#[test]
fn pareto_fronts_are_plotted_and_scored_from_front_csv() {
    // A hand-made Pareto run directory (what a `--objective pareto` run leaves): the policy's
    // in-band points and the optimiser's front in the 8d box (ideal (20.9, 0.015), reference
    // (22.4, 0.05), area 1.5 × 0.035).
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("8d/pareto/td3/trial-0");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(
        run.join("summary.json"),
        r#"{"problem":"8d","agent":"td3","objective":"vector","seed":0,"steps":10,
            "final_eval":{"step":10,"heat":21.5,"trip":0.03},"converged":true}"#,
    )
    .unwrap();
    std::fs::write(
        run.join("metrics.csv"),
        "step,reward,heat,trip,energy,in_band,surrogate_error,updates_per_s,nh\n\
         5,-0.5,21.8,0.04,20.0,0.9,,100,20\n10,-0.4,21.5,0.03,20.1,1.0,,100,30\n",
    )
    .unwrap();
    // Staircase (21.2, 0.04), (21.6, 0.025) and a dominated point (21.9, 0.045).
    std::fs::write(
        run.join("front.csv"),
        "heat,trip,u,on_front\n21.2,0.04,0,1\n21.6,0.025,0.5,1\n21.9,0.045,1,0\n",
    )
    .unwrap();
    std::fs::write(
        run.join("optimum_front.csv"),
        "heat,trip\n20.9,0.036\n22.28,0.0165\n",
    )
    .unwrap();
    let area = 1.5 * 0.035;
    let policy_nh = 100.0 * ((22.4 - 21.2) * (0.05 - 0.04) + (22.4 - 21.6) * (0.04 - 0.025)) / area;
    let optimum_nh =
        100.0 * ((22.4 - 20.9) * (0.05 - 0.036) + (22.4 - 22.28) * (0.036 - 0.0165)) / area;

    let summary = SweepSummary::gather(dir.path()).unwrap();
    assert_eq!(summary.rows.len(), 1);
    assert!((summary.rows[0].nh.mean - policy_nh).abs() < 1e-9);
    assert!((summary.problems[0].optimum_nh.unwrap() - optimum_nh).abs() < 1e-9);

    let r = learner(&["report", dir.path().to_str().unwrap()]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    let report = dir.path().join("report");
    assert_png(&report.join("pareto-8d.png"));
    assert_svg(&report.join("pareto-8d.svg"));
    let svg = std::fs::read_to_string(report.join("pareto-8d.svg")).unwrap();
    assert!(
        svg.contains(&format!("NH {policy_nh:.2}")),
        "the legend names the front's NH"
    );
    // NH over training is logged by this run: the curves have its panel.
    let curves = std::fs::read_to_string(report.join("curves-8d-pareto.svg")).unwrap();
    assert!(curves.contains("Pareto coverage"));
}

#[cfg(unix)]
#[test]
fn slurm_script_runs_each_trial_by_array_index() {
    // Stand in for Slurm: run the script once per array index, as sbatch would.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    let script = dir.path().join("sweep.sbatch");
    let w = learner(&[
        "sweep",
        "--problems",
        "8d",
        "--agents",
        "td3",
        "--objectives",
        "trip",
        "--trials",
        "2",
        "--steps",
        "600",
        "--out",
        out.to_str().unwrap(),
        "--slurm",
        script.to_str().unwrap(),
    ]);
    assert!(w.status.success(), "{}", text(&w.stderr));
    assert!(
        !out.join("8d").exists(),
        "--slurm writes the script and runs nothing"
    );
    let run = |task: &str| {
        Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", task)
            .env("LEARNER", env!("CARGO_BIN_EXE_learner"))
            .output()
            .unwrap()
    };
    for task in ["1", "0"] {
        let o = run(task);
        assert!(o.status.success(), "task {task}: {}", text(&o.stderr));
    }
    for k in 0..2 {
        let s = json(&out.join(format!("8d/trip/td3/trial-{k}/summary.json")));
        assert_eq!(
            (s["seed"].as_u64(), s["steps"].as_u64()),
            (Some(k), Some(600))
        );
        assert_eq!(s["objective"], "trip");
    }
    // A task past the table fails; a finished one is skipped.
    assert!(!run("2").status.success());
    assert!(text(&run("0").stdout).contains("done already"));
    // Gathered by the same summary code as a local sweep.
    let s = learner(&["summarize", out.to_str().unwrap()]);
    assert!(s.status.success(), "{}", text(&s.stderr));
    let rows = summary_rows(&std::fs::read_to_string(out.join("summary.csv")).unwrap());
    assert_eq!(rows.len(), 1);
    assert_eq!(&rows[0][..5], ["8d", "trip", "td3", "2", "0"]);
}

/// A stand-in for `learner train` that fails for seed 1 and otherwise writes a summary.
#[cfg(unix)]
fn fake_learner(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let path = dir.join("fake-learner");
    std::fs::write(
        &path,
        r#"#!/bin/sh
out=""; seed=""
while [ $# -gt 0 ]; do
  case "$1" in --out) out="$2"; shift ;; --seed) seed="$2"; shift ;; esac
  shift
done
if [ "$seed" = "1" ]; then echo "boom: seed 1" >&2; exit 3; fi
echo "{\"problem\":\"8d\",\"agent\":\"td3\",\"objective\":\"heat\",\"seed\":$seed,\"steps\":5,\"final_eval\":{\"heat\":21.0,\"trip\":0.03},\"converged\":true}" > "$out/summary.json"
"#,
    )
    .unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
    path
}

#[cfg(unix)]
#[test]
fn a_failing_trial_is_reported_and_the_others_finish() {
    let dir = tempfile::tempdir().unwrap();
    let exe = fake_learner(dir.path());
    let plan = SweepPlan {
        problems: vec!["8d".into()],
        objectives: vec!["heat".into()],
        agents: vec![AgentKind::Td3],
        trials: 3,
        steps: 5,
        seed_base: 0,
        config: None,
        out: dir.path().join("sweep"),
    };
    let mut events = Vec::new();
    let outcome = run_sweep(&plan, &exe, 2, &mut |e| events.push(e.clone())).unwrap();
    assert_eq!(outcome.finished, 2);
    assert_eq!(outcome.failed.len(), 1);
    let (failed, reason) = &outcome.failed[0];
    assert_eq!(failed.index, 1);
    assert!(reason.contains("exit status 3"), "{reason}");
    let log = std::fs::read_to_string(failed.log_path()).unwrap();
    assert!(
        log.contains("boom: seed 1"),
        "the failing trial's log is kept"
    );
    let failures = events
        .iter()
        .filter(|e| {
            matches!(
                e,
                lcrl_experiments::sweep::SweepEvent::Done {
                    status: TrialStatus::Failed { .. },
                    ..
                }
            )
        })
        .count();
    assert_eq!(failures, 1);

    let summary = SweepSummary::gather(&plan.out).unwrap();
    assert_eq!(
        (summary.rows[0].finished, summary.rows[0].unfinished),
        (2, 1)
    );
    assert_eq!(summary.unfinished.len(), 1);
    assert!(summary.to_markdown().contains("8d/heat/td3/trial-1"));
}
