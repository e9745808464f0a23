//! `env-server step`: drive one environment by hand, or check it against a reference, over
//! JSON lines on stdin/stdout.
//!
//! One command per line, one answer per command:
//! - `{"reset": {}}`, `{"reset": {"seed": 3}}` or `{"reset": {"state": [..]}}` → `{"obs": [..]}`
//! - `{"action": [..]}` → `{"obs", "action", "reward", "next_obs", "done", "terminated",
//!   "truncated", "constraint", "observables"}`, where `action` is the action as applied
//!   (clipped to the spec's bounds), `reward` is the objective alone (a number, or a list
//!   for the vector objective) and `constraint` is `C(o)`, which TD3 would add to it.
//! - anything else → `{"error": "line N: ..."}`; the tool goes on with the next line.
//!
//! Choices: an action before the first reset is an error (there is no observation to pair it
//! with), not an implicit reset; after `done` the environment decides (Pendulum asks for a
//! reset). JSON has no NaN or infinity, so action and state arrays also accept the strings
//! `"NaN"`, `"inf"` and `"-inf"`: they reach the environment, whose refusal of non-finite
//! values is then what the answer shows. Blank lines are skipped but still counted.

use std::io::{self, BufRead, Write};

use lcrl_physics::{Env, EnvError, Objective};
use serde::Serialize;
use serde_json::{Map, Value, json};

/// Run the loop until end of input. Only I/O failures end it early; a closed stdout (a
/// reader that has seen enough) ends it cleanly.
pub fn run(
    env: &mut dyn Env,
    objective: Objective,
    input: impl BufRead,
    mut output: impl Write,
) -> io::Result<()> {
    let mut session = Session {
        env,
        objective,
        obs: None,
    };
    let mut input = input;
    let mut buf = Vec::new();
    let mut line_no = 0usize;
    loop {
        buf.clear();
        if input.read_until(b'\n', &mut buf)? == 0 {
            return Ok(());
        }
        line_no += 1;
        let answer = match std::str::from_utf8(&buf) {
            Ok(text) if text.trim().is_empty() => continue,
            Ok(text) => session.handle(text),
            Err(_) => Err("not valid UTF-8".to_string()),
        };
        let answer = answer.unwrap_or_else(|message| {
            tracing::debug!(line = line_no, %message, "refused");
            json!({ "error": format!("line {line_no}: {message}") }).to_string()
        });
        let written = writeln!(output, "{answer}").and_then(|()| output.flush());
        match written {
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => return Ok(()),
            other => other?,
        }
    }
}

/// The answer to an action, fields in the order a reader scans them.
#[derive(Serialize)]
struct StepAnswer {
    obs: Vec<f64>,
    action: Vec<f64>,
    reward: Reward,
    next_obs: Vec<f64>,
    done: bool,
    terminated: bool,
    truncated: bool,
    constraint: f64,
    observables: Vec<f64>,
}

#[derive(Serialize)]
#[serde(untagged)]
enum Reward {
    Scalar(f64),
    Vector(Vec<f64>),
}

struct Session<'a> {
    env: &'a mut dyn Env,
    objective: Objective,
    /// The observation the next action is taken from; `None` before the first reset.
    obs: Option<Vec<f64>>,
}

impl Session<'_> {
    fn handle(&mut self, text: &str) -> Result<String, String> {
        let value: Value = serde_json::from_str(text).map_err(|e| {
            // Every command is one line: its column is the position that matters.
            let e = e.to_string().replace(" at line 1 column ", " at column ");
            format!("not a JSON command ({e})")
        })?;
        let Value::Object(command) = value else {
            return Err(format!(
                "expected an object such as {{\"reset\": {{}}}} or {{\"action\": [..]}}, got {}",
                kind_of(&value)
            ));
        };
        if command.len() != 1 {
            let keys: Vec<&str> = command.keys().map(String::as_str).collect();
            return Err(format!(
                "expected exactly one command (\"reset\" or \"action\"), got {keys:?}"
            ));
        }
        let (name, body) = command.into_iter().next().ok_or("empty command")?;
        match name.as_str() {
            "reset" => self.reset(body),
            "action" => self.step(&body),
            other => Err(format!(
                "unknown command {other:?}: expected \"reset\" or \"action\""
            )),
        }
    }

    fn reset(&mut self, body: Value) -> Result<String, String> {
        let args = match body {
            Value::Object(args) => args,
            Value::Null => Map::new(),
            other => {
                return Err(format!(
                    "reset takes an object ({{}}, {{\"seed\": S}} or {{\"state\": [..]}}), got {}",
                    kind_of(&other)
                ));
            }
        };
        if let Some(unknown) = args.keys().find(|k| *k != "seed" && *k != "state") {
            return Err(format!(
                "reset has unknown field {unknown:?}: expected \"seed\" or \"state\""
            ));
        }
        let obs = match (args.get("seed"), args.get("state")) {
            (Some(_), Some(_)) => return Err("reset takes a seed or a state, not both".into()),
            (Some(seed), None) => {
                let seed = seed
                    .as_u64()
                    .ok_or_else(|| format!("seed must be a non-negative integer, got {seed}"))?;
                self.env.reset(Some(seed)).map_err(|e| self.describe(e))?
            }
            (None, Some(state)) => {
                let state = numbers("state", state)?;
                self.check_len("state", &state, self.state_dim())?;
                self.env.reset_to(&state).map_err(|e| self.describe(e))?
            }
            (None, None) => self.env.reset(None).map_err(|e| self.describe(e))?,
        };
        self.obs = Some(obs.clone());
        Ok(json!({ "obs": obs }).to_string())
    }

    fn step(&mut self, body: &Value) -> Result<String, String> {
        let action = numbers("action", body)?;
        self.check_len("action", &action, self.env.spec().action_dim)?;
        let Some(obs) = self.obs.clone() else {
            return Err("action before the first reset: send {\"reset\": {}} first".into());
        };
        let step = self.env.step(&action).map_err(|e| self.describe(e))?;
        let spec = self.env.spec();
        // The env clips the same way; the echo shows what the machine was actually given.
        let applied: Vec<f64> = action
            .iter()
            .zip(spec.action_low.iter().zip(&spec.action_high))
            .map(|(&a, (&lo, &hi))| a.clamp(lo, hi))
            .collect();
        let reward = match self.objective {
            Objective::Vector => Reward::Vector(step.reward.clone()),
            _ => Reward::Scalar(step.reward.first().copied().unwrap_or(f64::NAN)),
        };
        self.obs = Some(step.next_obs.clone());
        let done = step.done();
        let answer = StepAnswer {
            obs,
            action: applied,
            reward,
            next_obs: step.next_obs,
            done,
            terminated: step.terminated,
            truncated: step.truncated,
            constraint: step.constraint,
            observables: step.observables,
        };
        // Straight to text: a `Value` would sort the fields.
        serde_json::to_string(&answer).map_err(|e| format!("cannot encode the answer ({e})"))
    }

    /// A reset state has the observation's meaning on CEBAF (normalised gradients, one per
    /// cavity) and `[θ, θ̇]` on Pendulum, whose observation is `(cos θ, sin θ, θ̇)`.
    fn state_dim(&self) -> usize {
        let spec = self.env.spec();
        if spec.problem == lcrl_physics::pendulum::PROBLEM_NAME {
            2
        } else {
            spec.action_dim
        }
    }

    fn check_len(&self, what: &str, v: &[f64], expected: usize) -> Result<(), String> {
        if v.len() == expected {
            return Ok(());
        }
        let problem = &self.env.spec().problem;
        Err(format!(
            "{what} has {} value{}, {problem} expects {expected}",
            v.len(),
            if v.len() == 1 { "" } else { "s" }
        ))
    }

    fn describe(&self, e: EnvError) -> String {
        match e {
            EnvError::NotReset => {
                "the episode has ended or not begun: send {\"reset\": {}} first".to_string()
            }
            other => other.to_string(),
        }
    }
}

/// An array of numbers, where the strings "NaN", "inf" and "-inf" stand for the values JSON
/// cannot spell.
fn numbers(what: &str, value: &Value) -> Result<Vec<f64>, String> {
    let Value::Array(items) = value else {
        return Err(format!(
            "{what} must be an array of numbers, got {}",
            kind_of(value)
        ));
    };
    items
        .iter()
        .enumerate()
        .map(|(i, item)| match item {
            Value::Number(n) => n
                .as_f64()
                .ok_or_else(|| format!("{what}[{i}] = {n} is not an f64")),
            Value::String(s) => match s.to_ascii_lowercase().as_str() {
                "nan" => Ok(f64::NAN),
                "inf" | "+inf" | "infinity" => Ok(f64::INFINITY),
                "-inf" | "-infinity" => Ok(f64::NEG_INFINITY),
                _ => Err(format!("{what}[{i}] = {s:?} is not a number")),
            },
            other => Err(format!("{what}[{i}] is {}, not a number", kind_of(other))),
        })
        .collect()
}

fn kind_of(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    use crate::problems::{EnvOptions, build_env};

    /// Cases per property: a few seconds in CI.
    const CASES: u32 = 1024;

    /// Valid commands of both problems.
    const COMMANDS: &[&str] = &[
        r#"{"reset": {}}"#,
        r#"{"reset": {"seed": 3}}"#,
        r#"{"reset": {"state": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]}}"#,
        r#"{"reset": {"state": [3.0, -1.0]}}"#,
        r#"{"reset": null}"#,
        r#"{"action": [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]}"#,
        r#"{"action": [1.5]}"#,
        r#"{"action": [-2.0]}"#,
        r#"{"action": ["NaN", "inf", "-inf", 1e308, -1e308, 5e-324, 0, -0]}"#,
    ];

    /// Fragments a broken command is made of.
    const PIECES: &[&str] = &[
        "{",
        "}",
        "[",
        "]",
        "\"",
        ",",
        ":",
        "null",
        "1e999",
        "18446744073709551616",
        "-1",
        "\u{0}",
        "\u{feff}",
        r#""NaN""#,
        r#""inf""#,
        r#""seed": 1"#,
        r#""state": []"#,
    ];

    /// One line: a valid command, one with a fragment or arbitrary bytes spliced in (at a
    /// random place, over up to 4 bytes), or arbitrary bytes.
    fn line() -> impl Strategy<Value = Vec<u8>> {
        let command = proptest::sample::select(COMMANDS).prop_map(|c| c.as_bytes().to_vec());
        let bytes = proptest::collection::vec(any::<u8>(), 0..24);
        let piece = prop_oneof![
            proptest::sample::select(PIECES).prop_map(|p| p.as_bytes().to_vec()),
            bytes.clone(),
        ];
        let spliced = (
            command.clone(),
            any::<prop::sample::Index>(),
            0usize..4,
            piece,
        )
            .prop_map(|(mut line, at, span, with)| {
                let at = at.index(line.len() + 1);
                let end = (at + span).min(line.len());
                line.splice(at..end, with);
                line
            });
        prop_oneof![2 => command, 2 => spliced, 1 => bytes]
    }

    /// Input: up to 16 lines.
    fn input() -> impl Strategy<Value = Vec<u8>> {
        proptest::collection::vec(line(), 0..16).prop_map(|lines| lines.join(&b'\n'))
    }

    /// Whether the tool answers `line` (it skips blank ones).
    fn answered(line: &[u8]) -> bool {
        std::str::from_utf8(line).map_or(true, |text| !text.trim().is_empty())
    }

    /// The answers to `input` on `problem`, checked: one JSON object per non-blank line.
    fn check(problem: &str, input: &[u8]) -> Vec<Value> {
        let (mut env, objective) = build_env(&EnvOptions {
            problem,
            ..Default::default()
        })
        .expect("a shipped problem");
        let mut output = Vec::new();
        run(env.as_mut(), objective, input, &mut output).expect("in-memory I/O cannot fail");
        let lines: Vec<&[u8]> = input.split_inclusive(|&b| b == b'\n').collect();
        let expected = lines.iter().filter(|l| answered(l)).count();
        let answers: Vec<Value> = String::from_utf8(output)
            .expect("answers are UTF-8")
            .lines()
            .map(|l| serde_json::from_str(l).expect("every answer is JSON"))
            .collect();
        assert_eq!(answers.len(), expected, "one answer per non-blank line");
        assert!(answers.iter().all(Value::is_object));
        answers
    }

    /// The inputs reach the environment: some of their lines are accepted commands.
    #[test]
    fn the_inputs_reach_past_the_parser() {
        use proptest::strategy::ValueTree;
        use proptest::test_runner::TestRunner;
        let mut runner = TestRunner::deterministic();
        let mut accepted = 0;
        for _ in 0..100 {
            let input = input().new_tree(&mut runner).expect("a case").current();
            let answers = check("8d", &input);
            accepted += answers.iter().filter(|a| a.get("obs").is_some()).count();
        }
        assert!(accepted >= 20, "{accepted} accepted commands in 100 inputs");
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: CASES,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn every_line_of_any_input_gets_one_answer_on_8d(input in input()) {
            check("8d", &input);
        }

        #[test]
        fn every_line_of_any_input_gets_one_answer_on_pendulum(input in input()) {
            check("pendulum", &input);
        }
    }
}
