//! Actors stop at the run's step budget: the env-server serves (almost) no step after the
//! learner's last one. Without the budget in the policy header each actor ran up to a full
//! transition buffer (128) ahead of the learner, and every one of those steps, served after
//! the end, would cost a real machine time.

use std::time::Duration;

use lcrl_proto::EnvClient;
use lcrl_tests::{Processes, actor, env_server, learner, run_id, small_config, transport};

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
    let config = small_config(dir.path());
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
    // A few steps per actor: those taken between the learner's count of what it holds and
    // the actor reading the header, and the rounding up of each actor's share.
    let slack = 4 * ACTORS;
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
