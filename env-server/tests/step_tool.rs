//! The `env-server` command-line tools, driven as a user would: through the binary, with the
//! physics recomputed here from the spec's formulas and the spec's 8d table.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_env-server");

/// The 8d table of docs/tables.md, verbatim.
const SPEC_8D: &str = "\
cavity_id,type,length,shunt_impedance,Q0,c2,c1,c0,trip_slope,trip_offset,max_gset,ops_gset_max
1L10-1,C20,0.5,960,5.224e9,-3.9364e7,0,5.224e9,1.866,6.217,5.76,5.76
1L10-2,C20,0.5,960,6.612e9,-2.0775e7,0,6.612e9,1.186,9.666,8.92,8.92
1L10-3,C20,0.5,960,4.299e9,-1.2698e7,0,4.299e9,1.441,9.697,9.2,9.2
1L10-4,C20,0.5,960,5.687e9,-4.0025e7,0,5.687e9,2.121,6.382,5.96,5.96
1L10-5,C20,0.5,960,4.762e9,-7.4406e7,0,4.762e9,2.461,4.388,4.0,4.0
1L10-6,C20,0.5,960,7.075e9,-3.1277e7,0,7.075e9,1.356,8.273,7.52,7.52
1L10-7,C20,0.5,960,4.916e9,-2.8214e7,0,4.916e9,1.696,7.103,6.6,6.6
1L10-8,C20,0.5,960,6.15e9,-2.3091e7,0,6.15e9,1.271,8.763,8.16,8.16
";

// The 8d problem row of the spec.
const E_TARGET: f64 = 20.08;
const DELTA_E: f64 = 0.40;
const HV_REF: [f64; 2] = [22.4, 0.05];
const HV_IDEAL: [f64; 2] = [20.9, 0.015];

fn run(args: &[&str], stdin: &str) -> Output {
    run_bytes(args, stdin.as_bytes())
}

fn run_bytes(args: &[&str], stdin: &[u8]) -> Output {
    let mut child = Command::new(BIN)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start env-server");
    child.stdin.take().unwrap().write_all(stdin).unwrap();
    child.wait_with_output().unwrap()
}

/// Run the step tool and parse every output line as JSON.
fn step_tool(args: &[&str], stdin: &str) -> Vec<Value> {
    let out = run(&[&["step"], args].concat(), stdin);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

fn assert_all_close(got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert!(close(*g, *w, tol), "{got:?} vs {want:?}");
    }
}

/// One cavity row as the spec defines its columns.
struct Row {
    length: f64,
    shunt: f64,
    c2: f64,
    c1: f64,
    c0: f64,
    trip_slope: f64,
    trip_offset: f64,
    max: f64,
}

fn spec_rows(csv: &str) -> Vec<Row> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            let f = |name: &str| cells[col(name)].parse::<f64>().unwrap();
            assert_eq!(cells[col("type")], "C20");
            Row {
                length: f("length"),
                shunt: f("shunt_impedance"),
                c2: f("c2"),
                c1: f("c1"),
                c0: f("c0"),
                trip_slope: f("trip_slope"),
                trip_offset: f("trip_offset"),
                max: f("ops_gset_max"),
            }
        })
        .collect()
}

/// `(E, H, T, gradients)` of a normalised action on the spec's 8d table (C20: min 3 MV/m).
fn physics_8d(action: &[f64]) -> (f64, f64, f64, Vec<f64>) {
    let rows = spec_rows(SPEC_8D);
    let (mut e, mut h, mut t, mut gs) = (0.0, 0.0, 0.0, vec![]);
    for (r, &a) in rows.iter().zip(action) {
        let a = a.clamp(-1.0, 1.0);
        let g = (a + 1.0) / 2.0 * (r.max - 3.0) + 3.0;
        let q = r.c2 * g * g + r.c1 * g + r.c0;
        e += g * r.length;
        h += g * g * r.length * 1e12 / (r.shunt * q);
        t += 3600.0 * (-10.268 + r.trip_slope * (g - r.trip_offset)).exp();
        gs.push(g);
    }
    (e, h, t, gs)
}

fn energy_penalty(e: f64) -> f64 {
    let (lo, hi) = (E_TARGET - DELTA_E, E_TARGET + DELTA_E);
    if e > hi {
        -5.0 * (e - hi)
    } else if e < lo {
        -5.0 * (lo - e)
    } else {
        0.0
    }
}

/// Gymnasium's Pendulum-v1 step from the spec: `(θ', θ̇', reward, KE)`.
fn pendulum_step(th: f64, thdot: f64, u: f64) -> (f64, f64, f64, f64) {
    let u = u.clamp(-2.0, 2.0);
    let pi = std::f64::consts::PI;
    let wrapped = (th + pi).rem_euclid(2.0 * pi) - pi;
    let cost = wrapped * wrapped + 0.1 * thdot * thdot + 0.001 * u * u;
    let new_thdot = (thdot + (3.0 * 10.0 / 2.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
    let new_th = th + new_thdot * 0.05;
    (new_th, new_thdot, -cost, 0.5 / 3.0 * new_thdot * new_thdot)
}

#[test]
fn cebaf_8d_round_trip_matches_the_spec_formulas() {
    let actions: [[f64; 8]; 3] = [
        [0.3, -0.2, 0.9, -0.7, 0.0, 0.5, -1.0, 0.1],
        // Out of range components: clipped to ±1.
        [1.7, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -3.0],
        [-1.0; 8],
    ];
    let start = [0.1, -0.1, 0.2, 0.0, 0.5, -0.5, 0.3, 0.0];
    let mut input = format!("{{\"reset\": {{\"state\": {start:?}}}}}\n");
    for a in &actions {
        input.push_str(&format!("{{\"action\": {a:?}}}\n"));
    }
    for objective in ["heat", "trip", "multi", "vector"] {
        let out = step_tool(&["--problem", "8d", "--objective", objective], &input);
        assert_eq!(out.len(), 1 + actions.len());
        assert_eq!(floats(&out[0]["obs"]), start.to_vec());
        let mut obs = start.to_vec();
        for (a, answer) in actions.iter().zip(&out[1..]) {
            let clipped: Vec<f64> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            let (e, h, t, _) = physics_8d(a);
            let hn = (h - HV_IDEAL[0]) / (HV_REF[0] - HV_IDEAL[0]);
            let tn = (t - HV_IDEAL[1]) / (HV_REF[1] - HV_IDEAL[1]);
            assert_eq!(floats(&answer["obs"]), obs);
            assert_eq!(floats(&answer["action"]), clipped);
            assert_eq!(floats(&answer["next_obs"]), clipped);
            assert_all_close(&floats(&answer["observables"]), &[e, h, t], 1e-9);
            assert!(close(
                answer["constraint"].as_f64().unwrap(),
                energy_penalty(e),
                1e-9
            ));
            assert_eq!(answer["done"], true);
            assert_eq!(answer["terminated"], true);
            assert_eq!(answer["truncated"], false);
            let reward = &answer["reward"];
            match objective {
                "heat" => assert!(close(reward.as_f64().unwrap(), -hn, 1e-9)),
                "trip" => assert!(close(reward.as_f64().unwrap(), -tn, 1e-9)),
                "multi" => assert!(close(reward.as_f64().unwrap(), -0.5 * (hn + tn), 1e-9)),
                _ => assert_all_close(&floats(reward), &[-hn, -tn], 1e-9),
            }
            obs = clipped;
        }
    }
}

#[test]
fn pendulum_round_trip_matches_gymnasiums_equations() {
    let (mut th, mut thdot): (f64, f64) = (3.0, 6.5);
    let actions = [0.5, 3.0, -7.0, 2.0, -1.0, 0.0, 1.5, 2.5];
    let mut input = format!("{{\"reset\": {{\"state\": [{th:?}, {thdot:?}]}}}}\n");
    for a in actions {
        input.push_str(&format!("{{\"action\": [{a:?}]}}\n"));
    }
    let out = step_tool(&["--problem", "pendulum"], &input);
    assert_eq!(out.len(), 1 + actions.len());
    assert_all_close(&floats(&out[0]["obs"]), &[th.cos(), th.sin(), thdot], 1e-12);
    for (a, answer) in actions.iter().zip(&out[1..]) {
        let (nth, nthdot, reward, ke) = pendulum_step(th, thdot, *a);
        assert_all_close(&floats(&answer["obs"]), &[th.cos(), th.sin(), thdot], 1e-12);
        assert_eq!(floats(&answer["action"]), vec![a.clamp(-2.0, 2.0)]);
        assert!(close(answer["reward"].as_f64().unwrap(), reward, 1e-12));
        assert_all_close(
            &floats(&answer["next_obs"]),
            &[nth.cos(), nth.sin(), nthdot],
            1e-12,
        );
        assert_all_close(&floats(&answer["observables"]), &[ke], 1e-12);
        let penalty = if ke > 2.0 { -5.0 * (ke - 2.0) } else { 0.0 };
        assert!(close(
            answer["constraint"].as_f64().unwrap(),
            penalty,
            1e-12
        ));
        assert_eq!(answer["done"], false);
        (th, thdot) = (nth, nthdot);
    }
    // A looser bound moves the constraint, nothing else.
    let loose = step_tool(&["--problem", "pendulum", "--tmax", "100"], &input);
    for (a, b) in out.iter().zip(&loose).skip(1) {
        assert_eq!(a["reward"], b["reward"]);
        assert_eq!(b["constraint"].as_f64().unwrap(), 0.0);
    }
}

#[test]
fn pendulum_episode_is_truncated_after_200_steps_and_needs_a_reset() {
    let mut input = String::from("{\"reset\": {\"seed\": 7}}\n");
    input.push_str(&"{\"action\": [1.0]}\n".repeat(201));
    input.push_str("{\"reset\": {}}\n{\"action\": [1.0]}\n");
    let out = step_tool(&["--problem", "pendulum"], &input);
    assert_eq!(out.len(), 204);
    for (i, answer) in out[1..=200].iter().enumerate() {
        assert_eq!(answer["terminated"], false);
        assert_eq!(answer["truncated"], i == 199, "step {}", i + 1);
        assert_eq!(answer["done"], i == 199);
    }
    let after = out[201]["error"].as_str().unwrap();
    assert!(
        after.starts_with("line 202:") && after.contains("reset"),
        "{after}"
    );
    assert!(out[202]["obs"].is_array());
    assert_eq!(out[203]["truncated"], false);
}

#[test]
fn resets_are_reproducible_by_seed() {
    for problem in ["8d", "pendulum"] {
        let input = "{\"reset\": {\"seed\": 3}}\n{\"reset\": {}}\n{\"reset\": {\"seed\": 3}}\n";
        let out = step_tool(&["--problem", problem], input);
        assert_eq!(out[0], out[2]);
        assert_ne!(out[0], out[1]);
        // `--seed S` seeds the generator that a plain reset draws from.
        let seeded = step_tool(&["--problem", problem, "--seed", "3"], "{\"reset\": {}}\n");
        assert_eq!(seeded[0], out[0]);
        let obs = floats(&out[1]["obs"]);
        if problem == "8d" {
            // Circle sampling: inside the unit ball.
            assert!(obs.iter().map(|x| x * x).sum::<f64>() <= 1.0);
        } else {
            assert!(close(obs[0].hypot(obs[1]), 1.0, 1e-12) && obs[2].abs() <= 1.0);
        }
    }
}

#[test]
fn bad_lines_get_errors_naming_the_problem_and_the_tool_goes_on() {
    let good = "{\"action\": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}";
    let cases: [(&str, &[&str]); 13] = [
        ("{\"action\": [0.1, 0.2]", &["not a JSON command"]),
        ("{\"jump\": 1}", &["unknown command", "jump"]),
        (
            "{\"action\": [0, 0, 0, 0, 0, 0, 0]}",
            &["action has 7 values, 8d expects 8"],
        ),
        (
            "{\"action\": [0, 0, 0, \"NaN\", 0, 0, 0, 0]}",
            &["action[3]", "not finite"],
        ),
        (
            "{\"action\": [0, 0, \"-inf\", 0, 0, 0, 0, 0]}",
            &["action[2]", "not finite"],
        ),
        (
            "{\"action\": [0, 0, \"x\", 0, 0, 0, 0, 0]}",
            &["action[2]", "not a number"],
        ),
        (
            "{\"action\": [0, null, 0, 0, 0, 0, 0, 0]}",
            &["action[1]", "null"],
        ),
        ("{\"action\": 0.5}", &["action must be an array"]),
        ("[1, 2]", &["expected an object"]),
        (
            "{\"reset\": {\"seed\": -1}}",
            &["seed must be a non-negative integer"],
        ),
        ("{\"reset\": {\"seed\": 1, \"state\": [0]}}", &["not both"]),
        (
            "{\"reset\": {\"state\": [0.5]}}",
            &["state has 1 value, 8d expects 8"],
        ),
        ("{\"reset\": {}, \"action\": [0]}", &["exactly one command"]),
    ];
    // Each bad line is followed by a good one, with a blank line (counted, not answered)
    // first so the line numbers are checked too.
    let mut input = String::from("\n{\"reset\": {\"seed\": 1}}\n");
    for (bad, _) in &cases {
        input.push_str(bad);
        input.push('\n');
        input.push_str(good);
        input.push('\n');
    }
    let out = step_tool(&["--problem", "8d"], &input);
    assert_eq!(out.len(), 1 + 2 * cases.len());
    for (k, (bad, wants)) in cases.iter().enumerate() {
        let error = out[1 + 2 * k]["error"]
            .as_str()
            .unwrap_or_else(|| panic!("{bad}: no error in {}", out[1 + 2 * k]));
        assert!(
            error.starts_with(&format!("line {}: ", 3 + 2 * k)),
            "{bad}: {error}"
        );
        for want in *wants {
            assert!(error.contains(want), "{bad}: {error}");
        }
        let next = &out[2 + 2 * k];
        assert!(
            next.get("error").is_none() && next["reward"].is_number(),
            "{bad}: {next}"
        );
    }
}

#[test]
fn invalid_utf8_and_non_finite_states_are_refused_and_the_tool_goes_on() {
    let mut input = b"{\"reset\": {\"state\": [\"inf\", 0.0]}}\n".to_vec();
    input.extend_from_slice(b"{\"action\": [\xff]}\n");
    input.extend_from_slice(b"{\"reset\": {\"state\": [1e999, 0.0]}}\n");
    input.extend_from_slice(b"{\"reset\": {\"state\": [0.5, 0.0]}}\n");
    let out = run_bytes(&["step", "--problem", "pendulum"], &input);
    assert!(out.status.success());
    let lines: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    let errors: Vec<&str> = lines[..3]
        .iter()
        .map(|l| l["error"].as_str().unwrap())
        .collect();
    assert!(
        errors[0].starts_with("line 1:") && errors[0].contains("state[0]"),
        "{errors:?}"
    );
    assert!(
        errors[1].starts_with("line 2:") && errors[1].contains("UTF-8"),
        "{errors:?}"
    );
    assert!(errors[2].starts_with("line 3:") && errors[2].contains("not a JSON command"));
    assert_eq!(
        floats(&lines[3]["obs"]),
        vec![0.5f64.cos(), 0.5f64.sin(), 0.0]
    );
}

#[test]
fn an_action_before_the_first_reset_is_an_error() {
    let out = step_tool(
        &["--problem", "pendulum"],
        "{\"action\": [0.0]}\n{\"reset\": {}}\n",
    );
    assert!(
        out[0]["error"]
            .as_str()
            .unwrap()
            .contains("before the first reset")
    );
    assert!(out[1]["obs"].is_array());
}

/// `(column, value)` pairs of each row, for comparing tables read by different code.
fn cells(csv: &str) -> Vec<Vec<(String, String)>> {
    let mut lines = csv.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(|c| match c.parse::<f64>() {
                    Ok(x) => format!("{x:e}"),
                    Err(_) => c.to_string(),
                }))
                .collect()
        })
        .collect()
}

fn temp_file(name: &str, text: &str) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn table_prints_the_spec_table_and_validates_a_users_table() {
    let out = run(&["table", "--problem", "8d"], "");
    assert!(out.status.success());
    let printed = String::from_utf8(out.stdout).unwrap();
    let mut want = cells(SPEC_8D);
    for row in &mut want {
        row.sort();
    }
    let mut got = cells(&printed);
    for row in &mut got {
        row.sort();
    }
    assert_eq!(got, want);
    assert!(printed.starts_with(SPEC_8D.lines().next().unwrap()));

    // The printed table is itself a valid table file that prints back the same.
    let path = temp_file("printed-8d.csv", &printed);
    let again = run(
        &[
            "table",
            "--problem",
            "8d",
            "--table",
            path.to_str().unwrap(),
        ],
        "",
    );
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert_eq!(String::from_utf8(again.stdout).unwrap(), printed);

    // A malformed one is refused with the file, line and column, exit status 2.
    let broken = SPEC_8D.replace("1L10-3,C20,0.5,", "1L10-3,C20,-0.5,");
    let path = temp_file("broken-8d.csv", &broken);
    let refused = run(
        &[
            "table",
            "--problem",
            "8d",
            "--table",
            path.to_str().unwrap(),
        ],
        "",
    );
    assert_eq!(refused.status.code(), Some(2));
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(
        message.contains("broken-8d.csv:4") && message.contains("length"),
        "{message}"
    );

    // So is a table with the wrong number of cavities, in every subcommand.
    let short: String = SPEC_8D.lines().take(8).map(|l| format!("{l}\n")).collect();
    let path = temp_file("short-8d.csv", &short);
    for args in [&["table"][..], &["optimum"], &["step"]] {
        let file = path.to_str().unwrap();
        let refused = run(&[args, &["--problem", "8d", "--table", file]].concat(), "");
        assert_eq!(refused.status.code(), Some(2), "{args:?}");
        assert!(
            String::from_utf8_lossy(&refused.stderr).contains("7 cavities"),
            "{args:?}"
        );
    }
}

#[test]
fn optimum_is_feasible_and_beats_the_rest_of_its_front() {
    let out = run(&["optimum", "--problem", "8d", "--front", "9"], "");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["problem"], "8d");
    let rows = spec_rows(SPEC_8D);
    for key in ["min_heat", "min_trip", "min_multi"] {
        let c = &json[key];
        let g = floats(&c["gradients"]);
        for (g, r) in g.iter().zip(&rows) {
            assert!((3.0 - 1e-9..=r.max + 1e-9).contains(g), "{key}: {g}");
        }
        // The reported numbers are the model's at the reported gradients.
        let a: Vec<f64> = g
            .iter()
            .zip(&rows)
            .map(|(g, r)| 2.0 * (g - 3.0) / (r.max - 3.0) - 1.0)
            .collect();
        let (e, h, t, _) = physics_8d(&a);
        assert!(close(c["energy"].as_f64().unwrap(), e, 1e-9), "{key}");
        assert!(close(c["heat"].as_f64().unwrap(), h, 1e-9), "{key}");
        assert!(close(c["trip"].as_f64().unwrap(), t, 1e-9), "{key}");
        assert!(
            (E_TARGET - DELTA_E - 1e-9..=E_TARGET + DELTA_E + 1e-9).contains(&e),
            "{key}: {e}"
        );
    }
    let min_heat = json["min_heat"]["heat"].as_f64().unwrap();
    let min_trip = json["min_trip"]["trip"].as_f64().unwrap();
    // The spec's calibration: 20.90 W and 0.0165 /h.
    assert!(
        close(min_heat, 20.90, 0.01) && close(min_trip, 0.0165, 0.01),
        "{min_heat} {min_trip}"
    );
    let front = json["front"].as_array().unwrap();
    assert!(front.len() >= 2);
    for point in front {
        let p = floats(point);
        assert!(p[0] >= min_heat - 1e-9 && p[1] >= min_trip - 1e-12, "{p:?}");
    }
    // Any configuration in the band heats at least as much: try the all-equal-fraction ones.
    for k in 0..=100 {
        let a = [-1.0 + 0.02 * k as f64; 8];
        let (e, h, _, _) = physics_8d(&a);
        if energy_penalty(e) == 0.0 {
            assert!(h >= min_heat - 1e-9, "{a:?}: {h}");
        }
    }
}

#[test]
fn unknown_problems_and_inapplicable_flags_exit_2_with_a_message() {
    let out = run(&["step", "--problem", "9d"], "");
    assert_eq!(out.status.code(), Some(2));
    let message = String::from_utf8_lossy(&out.stderr);
    for name in ["9d", "8d", "16d", "32d", "north-linac", "pendulum"] {
        assert!(message.contains(name), "{message}");
    }
    assert!(out.stdout.is_empty());
    for (args, want) in [
        (&["optimum", "--problem", "pendulum"][..], "pendulum"),
        (&["table", "--problem", "pendulum"], "pendulum"),
        (
            &["step", "--problem", "pendulum", "--objective", "heat"],
            "heat",
        ),
        (
            &["step", "--problem", "8d", "--objective", "reward"],
            "reward",
        ),
        (&["step", "--problem", "8d", "--tmax", "3"], "--tmax"),
        (
            &["step", "--problem", "pendulum", "--tmax", "-1"],
            "positive",
        ),
        (&["step"], "--problem"),
    ] {
        let out = run(args, "");
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(want),
            "{args:?}"
        );
    }
}

/// Garbage on stdin, the process as a user starts it: every line is answered (refused), the
/// tool ends normally at the end of its input (status 0, as for any input it can read), and
/// nothing panics or aborts (101, 134) — not a megabyte-long line, not JSON nested a hundred
/// thousand deep, not arbitrary bytes.
#[test]
fn garbage_on_stdin_is_refused_line_by_line_without_a_panic() {
    let mut input = Vec::new();
    // Arbitrary bytes from a fixed linear congruential generator (so a failure repeats).
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    for _ in 0..16_384 {
        x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        input.push((x >> 56) as u8);
    }
    input.push(b'\n');
    input.extend(std::iter::repeat_n(b'[', 100_000));
    input.push(b'\n');
    input.extend_from_slice(b"{\"action\": [");
    input.extend(std::iter::repeat_n(&b"1e308,"[..], 200_000).flatten());
    input.extend_from_slice(b"1]}\n");
    input.extend(std::iter::repeat_n(b'7', 1 << 20));
    input.push(b'\n');
    let non_blank = input
        .split(|&b| b == b'\n')
        .filter(|l| std::str::from_utf8(l).map_or(true, |t| !t.trim().is_empty()))
        .count();

    let mut child = Command::new(BIN)
        .args(["step", "--problem", "8d"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start env-server");
    // Written from a thread: the answers fill the stdout pipe while input is still going in.
    let mut stdin = child.stdin.take().expect("stdin");
    let writer = std::thread::spawn(move || stdin.write_all(&input));
    let out = child.wait_with_output().expect("env-server step ends");
    writer
        .join()
        .expect("writer thread")
        .expect("stdin written");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let answers: Vec<Value> = String::from_utf8(out.stdout)
        .expect("answers are UTF-8")
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    assert_eq!(answers.len(), non_blank);
    assert!(
        answers.iter().all(|a| a["error"].is_string()),
        "{answers:?}"
    );
}
