//! The actor process (distributed mode). Serial mode runs the same `Actor` inside the
//! learner process; the multi-process runtime lands with the distributed-runtime issue.

use clap::Parser;

/// lcrl actor: steps an env-server with a copy of the policy and publishes transitions.
#[derive(Debug, Parser)]
#[command(name = "actor", version, about)]
struct Cli {}

fn main() -> std::process::ExitCode {
    let _cli = Cli::parse();
    eprintln!(
        "actor: the multi-process runtime is not available in this build yet; \
         train in one process with `learner train --serial`"
    );
    std::process::ExitCode::from(2)
}
