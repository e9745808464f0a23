//! Actors stop at the run's step budget: the env-server serves not one step after the
//! learner's last one. Without a budget in the policy header each actor ran up to a full
//! transition buffer (128) ahead of the learner, and every one of those steps, served after
//! the end, would cost a real machine time.
//!
//! Each actor's grant is a sequence number of its own, so the steps it takes while its
//! transitions are on their way count against it. A learner that shares out "the steps
//! left" instead counts those steps twice whenever it publishes before they arrive; the
//! faster the learner, the more often: so the learner here has small networks, and
//! publishes after every update.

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
        "[td3]\nwarmup = 100\nhidden = [16, 16]\nbatch_size = 16\n\n\
         [constraint]\nsurrogate_hidden = [16, 16]\n\n[eval]\nevery = 500\nconfigurations = 10\n",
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
    // Without the budget both actors' buffers, 2 × 129 transitions, arrive after the end;
    // with shares of "the steps left", tens to a hundred.
    assert_eq!(
        stats.after_end, 0,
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
    assert_eq!(
        served,
        STEPS + stats.refused,
        "the env-server served {served} steps for a budget of {STEPS}; the learner's \
         counts: {stats:?}"
    );
    drop(client);
    lcrl_tests::stop_env_server(&mut procs, &run);
    lcrl_tests::assert_nothing_left(&run);
}
