//! Actors stop at the run's step budget: the env-server serves (almost) no step after the
//! learner's last one. Without the budget in the policy header each actor ran up to a full
//! transition buffer (128) ahead of the learner, and every one of those steps, served after
//! the end, would cost a real machine time.
//!
//! The learner here has the shipped networks (256-256, batch 256), so that, as in a real
//! run, it is the slow side. A learner much faster than its actors' round trips publishes
//! while an actor's latest transitions are still on their way; the header's count misses
//! them and that actor's next share repeats them (tens of steps with the toy networks of
//! the other tests). Anchoring each actor's share on its own accounted sequence number would
//! remove that; see docs/distributed-runtime.md.

use std::time::Duration;

use lcrl_proto::EnvClient;
use lcrl_tests::{Processes, actor, env_server, learner, run_id, transport};

const STEPS: u64 = 1500;
const ACTORS: u64 = 2;

#[test]
fn two_actors_stop_at_the_budget_and_the_server_serves_no_step_after_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("sb");
    let out = dir.path().join("run");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    let config = dir.path().join("config.toml");
    std::fs::write(
        &config,
        "[td3]\nwarmup = 100\n\n[eval]\nevery = 500\nconfigurations = 10\n",
    )
    .expect("config");
    procs.spawn(
        "learner",
        &mut learner(Some(&run), STEPS, 3, &config, &out),
        &dir.path().join("learner.log"),
    );
    for k in 0..ACTORS {
        procs.spawn(
            &format!("actor-{k}"),
            &mut actor(&run, k),
            &dir.path().join(format!("actor-{k}.log")),
        );
    }
    assert_eq!(procs.wait("learner", Duration::from_secs(180)), 0);
    for k in 0..ACTORS {
        assert_eq!(
            procs.wait(&format!("actor-{k}"), Duration::from_secs(30)),
            0
        );
    }
    let stats = transport(&out);
    assert_eq!(stats.inserted, STEPS);
    // Without the budget both actors' buffers, 2 × 129 transitions, arrive after the end. With
    // it, what an actor took between the learner's count and its reading of a header, and
    // the rounding up of each share: a few steps when the learner is the slow side, up to
    // about fifty seen on an idle 2-core machine; less than one actor's buffer.
    let slack = lcrl_proto::runtime::TRANSITION_BUFFER as u64;
    assert!(
        stats.after_end <= slack,
        "{} transitions arrived after the end",
        stats.after_end
    );
    let mut client =
        EnvClient::connect(&run, "8d", 90, Duration::from_secs(10)).expect("status client");
    let served = client
        .wait_for_status(Duration::from_secs(5), |s| s.steps_served >= STEPS)
        .expect("status")
        .expect("the server's counters")
        .steps_served;
    assert!(
        (STEPS..=STEPS + slack).contains(&served),
        "the env-server served {served} steps for a budget of {STEPS}"
    );
    drop(client);
    lcrl_tests::stop_env_server(&mut procs, &run);
    lcrl_tests::assert_nothing_left(&run);
}
