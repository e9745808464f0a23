//! The `hv`, `sweep`, `summarize` and `report` subcommands (the binary's side; the work is
//! in the library's `hypervolume`, `sweep` and `report` modules).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use lcrl_agents::config::AgentKind;
use lcrl_experiments::plots::{PlotError, RenderOptions};
use lcrl_experiments::report::data::read_points_csv;
use lcrl_experiments::report::local_accuracy::LocalAccuracyOptions;
use lcrl_experiments::report::summary::{SweepSummary, TrialRecord};
use lcrl_experiments::report::{ReportError, ReportOptions, write_report};
use lcrl_experiments::sweep::{
    SlurmOptions, SweepError, SweepEvent, SweepPlan, TrialStatus, run_sweep, write_slurm_script,
};
use lcrl_physics::Problem;
use lcrl_training::hypervolume::{normalised_hypervolume, pareto_front};

use crate::BadInput;

pub const HV_ABOUT: &str = "\
Normalised hypervolume NH = 100 · HV / box area of the (heat, trip) points in a CSV file, both
objectives minimised, computed exactly in 2D.

The file needs a header naming the columns heat and trip (in any order, any case; other columns
are ignored) and one point per row; every value must be a finite number. The box runs from the
ideal point (the good corner) to the reference point (the bad corner). As is the usual
convention, each point is first clipped into the box coordinate-wise: a point beyond the ideal
point counts as the ideal point, and a point worse than the reference in some coordinate lands on
the box's edge and adds nothing. NH is therefore between 0 and 100. Point order and duplicates do
not matter.

Example (the 8d problem's box): learner hv --ref 22.4,0.05 --ideal 20.9,0.015 front.csv";

#[derive(Debug, Args)]
pub struct HvArgs {
    /// Reference point H,T: the bad corner of the box (heat W, trip /h), e.g. 22.4,0.05.
    #[arg(long = "ref", value_name = "H,T", value_parser = parse_point)]
    reference: Option<[f64; 2]>,
    /// Ideal point H,T: the good corner of the box, e.g. 20.9,0.015.
    #[arg(long, value_name = "H,T", value_parser = parse_point)]
    ideal: Option<[f64; 2]>,
    /// Use a CEBAF problem's box (8d, 16d, 32d, north-linac); --ref and --ideal override it.
    #[arg(long)]
    problem: Option<String>,
    /// CSV file with columns heat,trip.
    file: PathBuf,
}

fn parse_point(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [h, t] = parts.as_slice() else {
        return Err(format!(
            "expected H,T (two numbers separated by a comma), got {s:?}"
        ));
    };
    let num = |x: &str| {
        x.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{x:?} is not a finite number"))
    };
    Ok([num(h)?, num(t)?])
}

pub fn hv(args: &HvArgs) -> anyhow::Result<()> {
    let problem = match &args.problem {
        Some(name) => Some(Problem::by_name(name).map_err(|e| BadInput(e.to_string()))?),
        None => None,
    };
    let (Some(reference), Some(ideal)) = (
        args.reference.or(problem.map(|p| p.hv_ref)),
        args.ideal.or(problem.map(|p| p.hv_ideal)),
    ) else {
        return Err(
            BadInput("give the box: --ref H,T and --ideal H,T, or --problem".into()).into(),
        );
    };
    if !(reference[0] > ideal[0] && reference[1] > ideal[1]) {
        return Err(BadInput(format!(
            "the reference point {reference:?} must be worse (larger) than the ideal point \
             {ideal:?} in both heat and trip"
        ))
        .into());
    }
    let points = read_points_csv(&args.file).map_err(|e| BadInput(e.to_string()))?;
    let nh = normalised_hypervolume(&points, reference, ideal);
    let outside = points
        .iter()
        .filter(|p| {
            p[0] < ideal[0] || p[0] > reference[0] || p[1] < ideal[1] || p[1] > reference[1]
        })
        .count();
    eprintln!(
        "{}: {} points, {} on the Pareto front, {outside} outside the box (clipped to it); \
         ideal ({}, {}), reference ({}, {})",
        args.file.display(),
        points.len(),
        pareto_front(&points).len(),
        ideal[0],
        ideal[1],
        reference[0],
        reference[1]
    );
    println!("{nh:.4}");
    Ok(())
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Problems, comma-separated (8d, 16d, 32d, north-linac, pendulum).
    #[arg(long, value_delimiter = ',', default_value = "8d")]
    problems: Vec<String>,
    /// Agents, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        value_enum,
        default_value = "td3,lc-td3,sparse-lc-td3"
    )]
    agents: Vec<AgentKind>,
    /// Objectives, comma-separated: heat, trip, multi, pareto (CEBAF); reward (pendulum).
    #[arg(long, value_delimiter = ',', default_value = "heat")]
    objectives: Vec<String>,
    /// Trials per problem, objective and agent; trial k has seed seed-base + k.
    #[arg(long, default_value_t = 8)]
    trials: usize,
    /// Environment steps of every trial.
    #[arg(long)]
    steps: u64,
    /// Trials running at once (default 1). With --slurm: the most array tasks running at once.
    #[arg(long)]
    jobs: Option<usize>,
    /// Sweep directory: <problem>/<objective>/<agent>/trial-<k>/ run directories, and
    /// summary.md / summary.csv.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Config file passed to every trial (`learner train --config`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Seed of trial 0.
    #[arg(long, default_value_t = 0)]
    seed_base: u64,
    /// Write a Slurm array job script (one trial per array task) to FILE instead of running.
    #[arg(long, value_name = "FILE")]
    slurm: Option<PathBuf>,
    /// With --slurm: the time limit of each array task (#SBATCH --time), e.g. 02:00:00.
    #[arg(long, requires = "slurm")]
    slurm_time: Option<String>,
}

/// Plan errors and resuming over other settings are the user's (exit status 2).
fn sweep_error(e: SweepError) -> anyhow::Error {
    match e {
        SweepError::Plan(_) | SweepError::Mismatch { .. } => BadInput(e.to_string()).into(),
        other => other.into(),
    }
}

pub fn sweep(args: &SweepArgs) -> anyhow::Result<()> {
    let plan = SweepPlan {
        problems: args.problems.clone(),
        objectives: args.objectives.clone(),
        agents: args.agents.clone(),
        trials: args.trials,
        steps: args.steps,
        seed_base: args.seed_base,
        config: args.config.clone(),
        out: args.out.clone(),
    };
    plan.validate().map_err(sweep_error)?;
    let exe = std::env::current_exe().context("locating the learner executable")?;
    if let Some(path) = &args.slurm {
        let opts = SlurmOptions {
            max_running: args.jobs,
            time: args.slurm_time.clone(),
        };
        write_slurm_script(&plan, &exe, &opts, path).map_err(sweep_error)?;
        println!(
            "wrote {} ({} array tasks); submit it with `sbatch {}`, then gather the results \
             with `learner summarize {}`",
            path.display(),
            plan.trials().len(),
            path.display(),
            plan.out.display()
        );
        return Ok(());
    }
    let total = plan.trials().len();
    let mut done = 0usize;
    let outcome = run_sweep(
        &plan,
        &exe,
        args.jobs.unwrap_or(1),
        &mut |event| match event {
            SweepEvent::Started { trial } => {
                eprintln!("[{done}/{total}] {}: started", trial.name())
            }
            SweepEvent::Done { trial, status } => {
                done += 1;
                match status {
                    TrialStatus::AlreadyDone => {
                        eprintln!("[{done}/{total}] {}: done already", trial.name())
                    }
                    TrialStatus::Finished { wall } => {
                        // The trial's result, read back from its directory; a trial whose
                        // files cannot be read says so here, and in the summary below.
                        let result = TrialRecord::load(
                            &trial.problem,
                            &trial.objective,
                            trial.agent.name(),
                            trial.index,
                            &trial.dir,
                        )
                        .map(|r| r.result_line().unwrap_or_else(|| "no summary.json".into()))
                        .unwrap_or_else(|e| format!("its results cannot be read: {e}"));
                        eprintln!(
                            "[{done}/{total}] {}: finished in {:.1} s: {result}",
                            trial.name(),
                            wall.as_secs_f64()
                        )
                    }
                    TrialStatus::Failed { reason, log } => eprintln!(
                        "[{done}/{total}] {}: FAILED ({reason}); log: {}",
                        trial.name(),
                        log.display()
                    ),
                }
            }
        },
    )
    .map_err(sweep_error)?;
    let summary = SweepSummary::gather(&plan.out)?;
    let [md, csv] = summary.write(&plan.out)?;
    println!(
        "{} trials: {} run now, {} done before, {} failed; summary: {} and {}",
        total,
        outcome.finished,
        outcome.already_done,
        outcome.failed.len(),
        md.display(),
        csv.display()
    );
    if outcome.failed.is_empty() {
        Ok(())
    } else {
        let names: Vec<String> = outcome.failed.iter().map(|(t, _)| t.name()).collect();
        anyhow::bail!(
            "{} trials failed ({}); their train.log files say why, and running the same \
             command again retries them",
            names.len(),
            names.join(", ")
        )
    }
}

#[derive(Debug, Args)]
pub struct SummarizeArgs {
    /// Sweep directory (from `learner sweep` or its Slurm script).
    dir: PathBuf,
}

pub fn summarize(args: &SummarizeArgs) -> anyhow::Result<()> {
    if !args.dir.is_dir() {
        return Err(BadInput(format!("{} is not a directory", args.dir.display())).into());
    }
    let summary = SweepSummary::gather(&args.dir)?;
    if summary.rows.is_empty() {
        return Err(BadInput(format!(
            "{} holds no <problem>/<objective>/<agent>/trial-<k> directories",
            args.dir.display()
        ))
        .into());
    }
    let [md, csv] = summary.write(&args.dir)?;
    print!("{}", summary.to_markdown());
    eprintln!("wrote {} and {}", md.display(), csv.display());
    Ok(())
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// A run directory (learner train --out) or a sweep directory (learner sweep --out).
    dir: PathBuf,
    /// Where to write the report (default DIR/report).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Skip the local-accuracy study (it re-evaluates every trained agent from its checkpoint).
    #[arg(long)]
    no_local_accuracy: bool,
    /// Local-accuracy study: random actions per start state and distance δ.
    #[arg(long, default_value_t = 16)]
    samples: usize,
    /// Local-accuracy study: start states (the evaluation states).
    #[arg(long, default_value_t = 8)]
    states: usize,
    /// Width of every figure in inches (text is 8 pt or more at this width); 3.5 is one
    /// column of a two-column paper, 7 a full page width.
    #[arg(long, default_value_t = 3.5, value_name = "INCHES")]
    figure_width_in: f64,
    /// Resolution of the PNG figures, pixels per inch.
    #[arg(long, default_value_t = 300.0)]
    dpi: f64,
}

pub fn report(args: &ReportArgs) -> anyhow::Result<()> {
    let opts = ReportOptions {
        out: args.out.clone(),
        local_accuracy: (!args.no_local_accuracy).then(|| LocalAccuracyOptions {
            samples: args.samples.max(1),
            states: args.states.max(1),
            ..LocalAccuracyOptions::default()
        }),
        render: RenderOptions {
            width_in: args.figure_width_in,
            dpi: args.dpi,
        },
    };
    let out = write_report(&args.dir, &opts).map_err(|e| match e {
        ReportError::NotARunOrSweep(_) | ReportError::Plot(PlotError::BadSize(_)) => {
            anyhow::Error::from(BadInput(e.to_string()))
        }
        other => other.into(),
    })?;
    for n in &out.notes {
        eprintln!("note: {n}");
    }
    println!(
        "report: {} ({} files)",
        out.index.display(),
        out.files.len() + 1
    );
    Ok(())
}

pub const EVALUATE_ABOUT: &str = "\
Score a run's deterministic policy again, without training: on the learner's model of the
problem (default) or on a running env-server (--on env-server --run-id R, a machine of its own).

RUN_DIR must hold config.toml (the run's configuration: problem, objective, table, evaluation
settings) and checkpoint.safetensors (the policy). The evaluation is the training loop's own:
with the run's eval.seed and eval.configurations it gives the numbers of the run's final
evaluation (summary.json). Writes, in --out (default RUN_DIR/evaluation):

  evaluation.csv   one row per configuration: index, seed, the policy's inputs (named as the
                   checkpoint's policy card names them), each cavity's gradient setting in MV/m
                   (named by cavity id), reward, energy (MeV), heat (W), trip (/h), in_band
                   (0/1); pareto runs one row per preference (the inputs end with alpha.heat,
                   alpha.trip), plus on_front; Pendulum one row per episode: its start state,
                   return, steps, in_band_fraction
  evaluation.json  the means, converged, the reference optimum and the gap in %, NH (pareto),
                   the count, the seed and where it was evaluated

Exit status: 0 done; 1 a failure while scoring (an env-server lost or refusing); 2 bad input
(no such directory, no config.toml or checkpoint.safetensors, a checkpoint of another problem
or table, a table whose hash is not the checkpoint's, an env-server of another problem).";

#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// The run directory (config.toml, checkpoint.safetensors).
    run_dir: PathBuf,
    /// Cavity table CSV to evaluate on instead of the run's; its hash must be the
    /// checkpoint's (the table the policy was trained on).
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
    /// Start states to score (CEBAF; episodes on Pendulum) [default: the run's
    /// eval.configurations, or eval.episodes].
    #[arg(long, value_name = "N")]
    configurations: Option<usize>,
    /// Seed of the first start state; configuration k is reset with S + k [default: the run's
    /// eval.seed].
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Where to score the policy.
    #[arg(long, value_enum, value_name = "WHERE", default_value = "model")]
    on: lcrl_training::distributed::EvaluateOn,
    /// With --on env-server: the env-server's run id.
    #[arg(long, value_name = "R")]
    run_id: Option<String>,
    /// With --on env-server: seconds to wait for the server, and for each round trip.
    #[arg(long, value_name = "SECONDS", default_value_t = 60.0)]
    timeout_s: f64,
    /// Pareto runs: evaluation preferences [default: the run's eval.preferences].
    #[arg(long, value_name = "K")]
    preferences: Option<usize>,
    /// Directory of evaluation.csv and evaluation.json [default: RUN_DIR/evaluation].
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

pub fn evaluate(args: &EvaluateArgs) -> anyhow::Result<()> {
    use lcrl_training::distributed::EvaluateOn;
    use lcrl_training::evaluate::{EvaluateOptions, Target, evaluate_run};
    let target = match (args.on, &args.run_id) {
        (EvaluateOn::Model, None) => Target::Model,
        (EvaluateOn::Model, Some(_)) => {
            return Err(BadInput(
                "--run-id names an env-server to evaluate on: give --on env-server too".into(),
            )
            .into());
        }
        (EvaluateOn::EnvServer, None) => {
            return Err(BadInput(
                "--on env-server needs --run-id R, the run id of the env-server".into(),
            )
            .into());
        }
        (EvaluateOn::EnvServer, Some(id)) => Target::EnvServer {
            run: lcrl_proto::RunId::new(id).map_err(|e| BadInput(format!("--run-id: {e}")))?,
            timeout: std::time::Duration::try_from_secs_f64(args.timeout_s)
                .ok()
                .filter(|t| !t.is_zero())
                .ok_or_else(|| {
                    BadInput(format!(
                        "--timeout-s must be a positive number of seconds, got {}",
                        args.timeout_s
                    ))
                })?,
        },
    };
    let options = EvaluateOptions {
        table: args.table.clone(),
        configurations: args.configurations,
        seed: args.seed,
        preferences: args.preferences,
        out: args.out.clone(),
    };
    let done = match evaluate_run(&args.run_dir, &target, &options) {
        Ok(done) => done,
        Err(e) if e.is_bad_input() => return Err(BadInput(e.to_string()).into()),
        Err(e) => {
            return Err(e).with_context(|| format!("evaluating {}", args.run_dir.display()));
        }
    };
    print!("{}", evaluation_table(&done));
    Ok(())
}

/// Rows of the stdout table at most: the files hold them all.
const TABLE_ROWS: usize = 8;

/// The summary and the first rows, as a plain-text table.
fn evaluation_table(done: &lcrl_training::evaluate::Evaluated) -> String {
    use std::fmt::Write as _;
    let s = &done.summary;
    let mut t = String::new();
    let step = s.step.map_or(String::new(), |n| format!(" at step {n}"));
    let _ = writeln!(
        t,
        "{} {} {}{step}: {} rows (seed {}), evaluated on {}{}",
        s.problem,
        s.agent,
        s.objective,
        s.configurations,
        s.eval_seed,
        s.evaluated_on,
        s.run_id
            .as_ref()
            .map_or(String::new(), |r| format!(" of run {r}"))
    );
    let pareto = done.rows.iter().any(|r| r.alpha_heat.is_some());
    let episodic = s.heat.is_none();
    if episodic {
        let _ = writeln!(
            t,
            "{:>6} {:>8} {:>10} {:>8}",
            "row", "seed", "return", "in band"
        );
    } else {
        let alpha = if pareto { "  α_heat" } else { "" };
        let _ = writeln!(
            t,
            "{:>6} {:>8}{alpha} {:>10} {:>10} {:>9} {:>7}",
            "row", "seed", "energy", "heat", "trip", "in band"
        );
    }
    for (i, r) in done.rows.iter().enumerate().take(TABLE_ROWS) {
        if episodic {
            let _ = writeln!(
                t,
                "{i:>6} {:>8} {:>10.2} {:>7.0}%",
                r.seed,
                r.reward,
                100.0 * r.in_band
            );
        } else {
            let alpha = r.alpha_heat.map_or(String::new(), |u| format!(" {u:>7.3}"));
            let _ = writeln!(
                t,
                "{i:>6} {:>8}{alpha} {:>10.3} {:>10.3} {:>9.5} {:>7}",
                r.seed,
                r.energy,
                r.heat,
                r.trip,
                if r.in_band >= 1.0 { "yes" } else { "no" }
            );
        }
    }
    if done.rows.len() > TABLE_ROWS {
        let _ = writeln!(t, "{:>6}", "…");
    }
    let opt = s.optimum.as_ref();
    match (s.heat, s.trip, s.energy) {
        (Some(heat), Some(trip), Some(energy)) => {
            let gap = |g: Option<f64>| g.map_or(String::new(), |g| format!(", gap {g:.2}%"));
            let _ = writeln!(
                t,
                "mean heat {heat:.3} W (optimum {}{}), trip {trip:.5} /h (optimum {}{}), energy \
                 {energy:.3} MeV",
                opt.map_or("n/a".into(), |o| format!("{:.3}", o.min_heat)),
                gap(s.gap_heat_pct),
                opt.map_or("n/a".into(), |o| format!("{:.5}", o.min_trip)),
                gap(s.gap_trip_pct),
            );
        }
        _ => {
            let _ = writeln!(t, "mean return {:.2}", s.reward);
        }
    }
    let nh = match (s.nh, s.optimum_nh) {
        (Some(nh), Some(o)) => format!(", NH {nh:.2} (optimiser front {o:.2})"),
        (Some(nh), None) => format!(", NH {nh:.2}"),
        _ => String::new(),
    };
    let _ = writeln!(
        t,
        "in band {:.0}%, converged {}{}{nh}",
        100.0 * s.in_band,
        s.converged,
        s.gap_pct
            .map_or(String::new(), |g| format!(", gap {g:.2}%")),
    );
    let _ = writeln!(t, "results: {}", done.out.display());
    t
}
