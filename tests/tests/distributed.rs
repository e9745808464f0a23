//! The distributed runtime end to end: env-server, actor and learner processes over
//! iceoryx2 (the release binaries, built first by the README's test command).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use lcrl_proto::RunId;
use lcrl_tests::{
    Processes, SMALL_CONFIG, actor, assert_nothing_left, env_server, evaluations, learner, log_of,
    run_id, small_config, stop_env_server, transport,
};

/// Stop the env-server cleanly and check that the run left no file behind.
fn finish(procs: &mut Processes, run: &RunId) {
    stop_env_server(procs, run);
    assert_nothing_left(run);
}

fn tensors(path: &Path) -> BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).expect("checkpoint");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    st.tensors()
        .into_iter()
        .map(|(name, view)| (name, view.data().to_vec()))
        .collect()
}

#[test]
fn lockstep_with_one_actor_reproduces_the_serial_weights_bit_for_bit() {
    let dir = tempfile::tempdir().expect("tempdir");
    // With exploration over decades: the actor learns them from the run settings, and one
    // that explored at the plain σ would give other transitions and other weights.
    let config = dir.path().join("config.toml");
    let decades = SMALL_CONFIG.replacen("[td3]\n", "[td3]\nexploration_decades = 2.0\n", 1);
    assert_ne!(decades, SMALL_CONFIG);
    std::fs::write(&config, decades).expect("writing the config");
    let (steps, seed) = (600, 11);
    let run = run_id("ls");
    let mut procs = Processes::new(&run);

    let serial = dir.path().join("serial");
    let status = learner(None, steps, seed, &config, &serial)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("serial learner");
    assert!(status.success());

    let dist = dir.path().join("dist");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        learner(Some(&run), steps, seed, &config, &dist).arg("--lockstep"),
        &dir.path().join("learner.log"),
    );
    procs.spawn(
        "actor",
        actor(&run, 0).arg("--lockstep"),
        &dir.path().join("actor.log"),
    );
    let learner_status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(
        learner_status,
        0,
        "learner: {}",
        log_of(&dir.path().join("learner.log"))
    );
    assert_eq!(procs.wait("actor", Duration::from_secs(10)), 0);
    finish(&mut procs, &run);

    let t = transport(&dist);
    assert_eq!((t.inserted, t.gaps, t.duplicates), (steps, 0, 0));
    let a = tensors(&serial.join("checkpoint.safetensors"));
    let b = tensors(&dist.join("checkpoint.safetensors"));
    let policy: Vec<&String> = a.keys().filter(|k| k.starts_with("actor.")).collect();
    assert!(!policy.is_empty(), "no actor tensors in {:?}", a.keys());
    for name in policy {
        assert!(
            a[name] == b[name],
            "tensor {name} differs from the serial run's"
        );
    }
    // Everything else too (critics, surrogate, library): the same training, step by step.
    assert_eq!(a, b);
    // The same evaluations (updates/s aside).
    let metrics = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p.join("metrics.csv"))
            .expect("metrics")
            .lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(7);
                f.join(",")
            })
            .collect()
    };
    assert_eq!(metrics(&serial), metrics(&dist));
    // And the same training log (updates/s aside): losses, rates, σ and episode returns as
    // the learner sees them from the actor's transitions.
    let train_log = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p.join("train.csv"))
            .expect("train.csv")
            .lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(12);
                f.join(",")
            })
            .collect()
    };
    let log = train_log(&dist);
    assert!(log.len() > 1, "train.csv has rows");
    assert_eq!(train_log(&serial), log);
}

#[test]
fn two_actors_lose_and_duplicate_no_transition() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    // Long enough that the learner, not the actors, sets the pace for most of the run.
    let steps = 12_000;
    let run = run_id("tw");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        &mut learner(Some(&run), steps, 3, &config, &out),
        &dir.path().join("learner.log"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &dir.path().join(format!("actor{id}.log")),
        );
    }
    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "{}", log_of(&dir.path().join("learner.log")));
    for id in [0, 1] {
        assert_eq!(
            procs.wait(&format!("actor{id}"), Duration::from_secs(10)),
            0
        );
    }
    finish(&mut procs, &run);

    let t = transport(&out);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0));
    assert_eq!(t.inserted, steps);
    assert_eq!(t.received_per_actor.values().sum::<u64>(), steps);
    assert_eq!(
        t.received_per_actor.keys().copied().collect::<Vec<_>>(),
        vec![0, 1]
    );
    // The learner takes turns over its actors: each one's share is near a half. (Taking
    // them as iceoryx2 serves them, the first publisher with data, gave 8718 and 3282.)
    assert!(
        t.received_per_actor.values().all(|&n| n >= steps * 2 / 5),
        "unfair shares: {:?}",
        t.received_per_actor
    );
    assert!(out.join("summary.json").exists());
    assert!(out.join("checkpoint.safetensors").exists());
}

#[test]
fn a_killed_actor_does_not_stop_training_and_a_new_one_gets_current_weights() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    // Long enough that the late actor normally joins mid-run (a few seconds of training).
    let steps = 12_000;
    let run = run_id("kl");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        &mut learner(Some(&run), steps, 4, &config, &out),
        &dir.path().join("learner.log"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &dir.path().join(format!("actor{id}.log")),
        );
    }
    // Mid-run: after the first evaluation (step 500) is in metrics.csv.
    let deadline = Instant::now() + Duration::from_secs(60);
    while evaluations(&out) < 1 {
        assert!(Instant::now() < deadline, "no evaluation within a minute");
        std::thread::sleep(Duration::from_millis(10));
    }
    procs.signal("actor0", "-KILL");
    procs.wait("actor0", Duration::from_secs(5));
    let late_log = dir.path().join("actor2.log");
    procs.spawn("actor2", &mut actor(&run, 2), &late_log);

    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "{}", log_of(&dir.path().join("learner.log")));
    for name in ["actor1", "actor2"] {
        assert_eq!(procs.wait(name, Duration::from_secs(10)), 0, "{name}");
    }
    stop_env_server(&mut procs, &run);
    // Nothing is left, not even the killed actor's node files: the run's last release also
    // removes what iceoryx2's cleanup of a dead node leaves when it stops half-way.
    assert_nothing_left(&run);

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates), (0, 0));
    // The killed actor stopped contributing mid-run. Whether the late one also stepped
    // before the end depends on timing (training is fast), so only its join is asserted.
    assert!(t.received_per_actor.get(&0).is_some_and(|&n| n < steps));
    // The late joiner started from the learner's current policy, not the initial one.
    let log = log_of(&late_log);
    let version: u64 = log
        .split("at policy version ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no join line in {log}"));
    assert!(version > 0, "the late actor joined at version {version}");
}

#[test]
fn a_learner_refuses_an_env_server_of_another_machine_naming_the_difference() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let run = run_id("hs");
    let mut procs = Processes::new(&run);
    // The server minimises the trip rate; the learner is asked for heat.
    procs.spawn(
        "env-server",
        env_server(&run).args(["--objective", "trip"]),
        &dir.path().join("es.log"),
    );
    let log = dir.path().join("learner.log");
    procs.spawn(
        "learner",
        &mut learner(Some(&run), 500, 1, &config, &dir.path().join("run")),
        &log,
    );
    assert_eq!(procs.wait("learner", Duration::from_secs(60)), 2);
    let text = log_of(&log);
    assert!(
        text.contains("objective: env-server 8d has trip, learner 8d has heat"),
        "{text}"
    );
    finish(&mut procs, &run);
}
