//! Each subcommand's `--help` lists the problems it accepts, and only those.

fn help(subcommand: &str) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_env-server"))
        .args([subcommand, "--help"])
        .output()
        .expect("env-server");
    assert!(o.status.success(), "{subcommand} --help");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn help_lists_only_the_problems_a_subcommand_accepts() {
    // optimum and table need a cavity table: CEBAF problems only.
    for subcommand in ["optimum", "table"] {
        let text = help(subcommand);
        assert!(text.contains("8d, 16d, 32d or north-linac"), "{text}");
        assert!(!text.contains("pendulum"), "{subcommand} --help: {text}");
        let refused = std::process::Command::new(env!("CARGO_BIN_EXE_env-server"))
            .args([subcommand, "--problem", "pendulum"])
            .output()
            .expect("env-server");
        assert_eq!(refused.status.code(), Some(2), "{subcommand} --problem pendulum");
    }
    // step serves Pendulum too.
    assert!(help("step").contains("pendulum"));
}
