//! The loaders of what a user hands the programs, on any text: the cavity-table loader
//! (and the environment built from a table it accepts) and the TOML training-config loader
//! never panic; they accept or refuse. Inputs are arbitrary text and valid files with a few
//! edits (tokens such as `nan`, `inf`, huge numbers, separators), which reach past the
//! first check.

use lcrl_agents::config::AgentKind;
use lcrl_physics::{CebafEnv, Env, Objective, Problem, parse_table, write_table};
use lcrl_training::config::TrainConfig;
use proptest::prelude::*;

/// Cases per property: a few seconds for the whole file in CI.
const CASES: u32 = 1024;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

const SHIPPED_8D: &str = include_str!("../../physics/tables/8d.csv");

/// Short strings that a malformed file is made of.
const TOKENS: &[&str] = &[
    "",
    "0",
    "-0",
    "-1",
    "1",
    "0.5",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-320",
    "1e400",
    "18446744073709551616",
    "9223372036854775807",
    ",",
    ",,",
    "\n",
    "\r\n",
    "#",
    "\"",
    "'",
    "=",
    "[",
    "]",
    "{",
    "}",
    ".",
    "e",
    "\u{0}",
    "é",
    " ",
    "C20",
    "C100",
    "Q0",
    "type",
    "[td3]",
    "[[td3]]",
    "hidden = []",
    "hidden = [0]",
    "batch_size = 0",
    "steps = -1",
    "problem = \"16d\"",
    "tau = 2.0",
];

/// A token or a few arbitrary characters.
fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        proptest::sample::select(TOKENS).prop_map(str::to_string),
        proptest::collection::vec(any::<char>(), 0..6).prop_map(String::from_iter),
    ]
}

/// `valid` with up to 6 edits, each replacing a span of up to 12 characters (possibly
/// empty: an insertion) with a token (possibly empty: a deletion).
fn edited(valid: String) -> impl Strategy<Value = String> {
    let chars = valid.chars().count();
    proptest::collection::vec((0..=chars, 0usize..12, token()), 0..6).prop_map(move |edits| {
        let mut text: Vec<char> = valid.chars().collect();
        for (at, span, with) in edits {
            let at = at.min(text.len());
            let end = (at + span).min(text.len());
            text.splice(at..end, with.chars());
        }
        text.into_iter().collect()
    })
}

/// Text from a small alphabet of table and TOML characters plus any character.
fn arbitrary_text() -> impl Strategy<Value = String> {
    let common =
        proptest::sample::select("0123456789.,-+e\n#\"= []abcQ_".chars().collect::<Vec<_>>());
    proptest::collection::vec(prop_oneof![4 => common, 1 => any::<char>()], 0..400)
        .prop_map(String::from_iter)
}

/// Load a table; for one it accepts, the documented round trip holds, and an 8d table makes
/// an environment that takes a reset and a step.
fn check_table(text: &str) {
    let Ok(linac) = parse_table(text, "t.csv") else {
        return;
    };
    assert_eq!(
        parse_table(&write_table(&linac), "w.csv").expect("a written table parses"),
        linac
    );
    let problem = Problem::by_name("8d").expect("8d exists");
    if let Ok(mut env) = CebafEnv::new(problem, linac, Objective::Heat, 1) {
        env.reset(Some(1)).expect("a simulator's reset cannot fail");
        let action: Vec<f64> = (env.spec().action_low.iter())
            .zip(&env.spec().action_high)
            .map(|(lo, hi)| 0.5 * (lo + hi))
            .collect();
        let _ = env.step(&action);
    }
}

/// Load a config over each agent's 8d defaults and validate what loads.
fn check_config(text: &str) {
    for agent in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        if let Ok(cfg) = TrainConfig::from_toml_over_defaults(text, "config.toml", "8d", agent) {
            let _ = cfg.validate();
        }
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn the_table_loader_takes_arbitrary_text(text in arbitrary_text()) {
        check_table(&text);
    }

    #[test]
    fn the_table_loader_takes_edits_of_the_shipped_table(text in edited(SHIPPED_8D.to_string())) {
        check_table(&text);
    }

    #[test]
    fn the_config_loader_takes_arbitrary_text(text in arbitrary_text()) {
        check_config(&text);
    }

    #[test]
    fn the_config_loader_takes_edits_of_a_full_config(
        text in edited(TrainConfig::defaults("8d", AgentKind::SparseLcTd3).to_toml())
    ) {
        check_config(&text);
    }
}

/// The edits start from files the loaders accept.
#[test]
fn the_unedited_files_load() {
    assert!(parse_table(SHIPPED_8D, "8d.csv").is_ok());
    let text = TrainConfig::defaults("8d", AgentKind::SparseLcTd3).to_toml();
    let cfg = TrainConfig::from_toml_over_defaults(&text, "config.toml", "8d", AgentKind::Td3)
        .expect("the defaults load");
    assert!(cfg.validate().is_ok());
}

/// The edited files reach past the first check: a fair share of them still loads, so the
/// properties above exercise what comes after parsing (the round trip, the environment,
/// validation), not only the parser's first refusal.
#[test]
fn the_edits_reach_past_the_first_check() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::TestRunner;
    let mut runner = TestRunner::deterministic();
    let mut share = |strategy: &dyn Fn() -> BoxedStrategy<String>, loads: &dyn Fn(&str) -> bool| {
        let n = 200;
        let ok = (0..n)
            .filter(|_| loads(&strategy().new_tree(&mut runner).expect("a case").current()))
            .count();
        ok as f64 / n as f64
    };
    let tables = share(&|| edited(SHIPPED_8D.to_string()).boxed(), &|t| {
        parse_table(t, "t.csv").is_ok()
    });
    let config = TrainConfig::defaults("8d", AgentKind::SparseLcTd3).to_toml();
    let configs = share(&|| edited(config.clone()).boxed(), &|t| {
        TrainConfig::from_toml_over_defaults(t, "config.toml", "8d", AgentKind::Td3).is_ok()
    });
    assert!(
        tables > 0.1 && configs > 0.1,
        "tables {tables}, configs {configs}"
    );
}
