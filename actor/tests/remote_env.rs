//! A [`RemoteEnv`] against a real env-server, served by a thread of this test process over
//! iceoryx2: a reset or step the server refuses, and one the server is gone for, fail with
//! the connection's own error ([`EnvError::Remote`] holding the [`ClientError`]), never with
//! [`EnvError::NotReset`] or an empty observation. Every test has its own run id (its own
//! iceoryx2 prefix and root); its server is stopped and the run's files removed when it ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use lcrl_actor::remote::{RemoteEnv, client_error, into_client_error, server_lost};
use lcrl_env_server::serve::{ServeArgs, ServeError, serve};
use lcrl_env_server::simulator::Simulator;
use lcrl_physics::{Env, EnvError};
use lcrl_proto::ramp::largest_change;
use lcrl_proto::{ClientError, RunId, Status};

/// Generous: the machine is shared, and the server may start while others build.
const TIMEOUT: Duration = Duration::from_secs(20);

/// A run id no other test (in this or a parallel test process) uses; its files are removed
/// on drop. Declare it before the run's server and clients, so they are dropped first.
struct Run(RunId);

impl Run {
    fn new(tag: &str) -> Self {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let tag: String = tag.chars().take(5).collect();
        Self(RunId::new(&format!("{tag}{}-{n}", std::process::id())).expect("valid run id"))
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        RemoteEnv::disconnect();
        let _ = self.0.release();
        for f in self.0.leftover_files() {
            let _ = std::fs::remove_file(f);
        }
        let _ = std::fs::remove_dir_all(self.0.root_dir());
    }
}

/// `env-server serve` on a thread of this process, until [`Server::stop`] or its drop.
struct Server {
    shutdown: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), ServeError>>>,
}

impl Server {
    fn start(run: &RunId, problem: &str, max_step_change: Option<f64>) -> Self {
        Self::start_with(run, problem, |a| a.max_step_change = max_step_change)
    }

    /// A server with the defaults of [`Server::start`] and `edit`'s changes.
    fn start_with(run: &RunId, problem: &str, edit: impl FnOnce(&mut ServeArgs)) -> Self {
        let mut args = ServeArgs {
            problem: problem.into(),
            table: None,
            objective: None,
            run_id: run.to_string(),
            max_step_change: None,
            max_change_per_s: None,
            energy_interlock: None,
            watchdog_ms: None,
            seed: 0,
            action_tolerance: lcrl_env_server::protection::DEFAULT_TOLERANCE,
            max_actors: 4,
            stats_file: None,
        };
        edit(&mut args);
        let shutdown = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&shutdown);
        let thread = std::thread::spawn(move || serve(&args, Some(&flag)));
        Self {
            shutdown,
            thread: Some(thread),
        }
    }

    /// Stop serving and wait for the server's ports to be gone.
    fn stop(&mut self) {
        self.shutdown.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            thread
                .join()
                .expect("the server thread panicked")
                .expect("the server stopped cleanly");
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shutdown.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[test]
fn a_protected_machine_is_moved_by_ramps_whose_every_step_the_server_applies() {
    let run = Run::new("ramp");
    let stats = std::env::temp_dir().join(format!("{}-stats.json", run.0.as_str()));
    let (limit, rate) = (0.05, 20.0);
    let file = stats.clone();
    let mut server = Server::start_with(&run.0, "8d", |a| {
        a.max_step_change = Some(limit);
        a.max_change_per_s = Some(rate);
        a.energy_interlock = Some(0.0);
        a.stats_file = Some(file);
    });
    let mut env = RemoteEnv::connect(&run.0, "8d", 1, TIMEOUT, 7).expect("connecting");
    let band = env.spec().constraint;
    let in_band = |e: f64| band.lower <= e && e <= band.upper;
    // The episode starts where the machine stands: its operating setting.
    let start = env.reset(None).expect("a reset in place");
    assert_eq!(start, env.read().expect("read").obs);
    // A far in-band setting: another seed's operating setting.
    let target = Simulator::new("8d", None, None)
        .unwrap()
        .operating_state(99)
        .unwrap();
    let far = largest_change(&start, &target);
    assert!(far > 0.3, "test premise: {far}");
    let began = Instant::now();
    let step = env.step(&target).expect("every ramp step applied");
    assert_eq!(step.next_obs, target);
    assert!(in_band(step.observables[0]));
    let ramp = env.ramp_steps().to_vec();
    assert!(
        ramp.len() as f64 >= far / limit,
        "{} steps for {far}",
        ramp.len()
    );
    // Straight between two in-band settings: in band all the way.
    for (setting, s) in &ramp {
        assert_eq!(&s.next_obs, setting);
        assert!(in_band(s.observables[0]), "{} MeV", s.observables[0]);
    }
    // Paced to the rate limit: the whole move no faster than it allows.
    assert!(began.elapsed().as_secs_f64() >= far / rate);
    assert_eq!(env.machine_steps(), ramp.len() as u64 + 1);
    // reset_to walks back, then starts its episode there.
    assert_eq!(env.reset_to(&start).expect("a ramped reset_to"), start);
    server.stop();
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("the stats file"))
            .expect("JSON");
    let _ = std::fs::remove_file(&stats);
    assert_eq!(record["refused"], serde_json::json!({}), "{record}");
    assert_eq!(record["interlock_trips"], 0);
    assert!(record["max_step_change_applied"].as_f64().unwrap() <= limit);
    assert!(record["steps_applied"].as_u64().unwrap() >= 2 * ramp.len() as u64);
}

#[test]
fn a_ramp_the_interlock_stops_is_refused_or_for_training_the_setting_it_reached() {
    let run = Run::new("rtrip");
    let _server = Server::start_with(&run.0, "8d", |a| {
        a.max_step_change = Some(0.05);
        a.energy_interlock = Some(0.0);
    });
    let mut env = RemoteEnv::connect(&run.0, "8d", 1, TIMEOUT, 7).expect("connecting");
    let band = env.spec().constraint;
    let in_band = |e: f64| band.lower <= e && e <= band.upper;
    // Every cavity at its top: far above the band.
    let top = vec![1.0; 8];
    // A training actor's: the last setting the ramp reached, in band, is the outcome.
    env.keep_stopped_ramps();
    let start = env.reset(None).expect("a reset in place");
    let step = env.step(&top).expect("the ramp's last setting");
    let reached = env.applied_action().expect("stopped short").to_vec();
    assert_eq!(step.next_obs, reached);
    assert!(in_band(step.observables[0]), "{:?}", step.observables);
    assert!(step.terminated);
    // On the straight line toward the target, short of it.
    let t = (reached[0] - start[0]) / (top[0] - start[0]);
    assert!(0.0 < t && t < 1.0, "{t}");
    for i in 0..8 {
        assert!((start[i] + t * (top[i] - start[i]) - reached[i]).abs() < 1e-9);
    }
    // A deployment's (the default): the trip is the step's refusal.
    let mut deploying = RemoteEnv::connect(&run.0, "8d", 2, TIMEOUT, 7).expect("connecting");
    deploying.reset(None).expect("a reset in place");
    let e = deploying
        .step(&top)
        .expect_err("a deployment's ramp out of the band");
    assert!(
        matches!(
            client_error(&e),
            Some(ClientError::Refused {
                status: Status::InterlockTripped,
                ..
            })
        ),
        "{e}"
    );
    assert!(deploying.applied_action().is_none());
}

#[test]
fn a_server_restarted_mid_ramp_leaves_the_machine_in_band_and_the_client_starts_there() {
    let run = Run::new("rrst");
    // Small, slow steps: a far move takes dozens of them, paced over a good part of a
    // second, so the server can go away in the middle.
    let protect = |a: &mut ServeArgs| {
        a.max_step_change = Some(0.02);
        a.max_change_per_s = Some(0.5);
        a.energy_interlock = Some(0.0);
    };
    let server = Server::start_with(&run.0, "8d", protect);
    let mut env = RemoteEnv::connect(&run.0, "8d", 1, TIMEOUT, 7).expect("connecting");
    let band = env.spec().constraint;
    let in_band = |e: f64| band.lower <= e && e <= band.upper;
    let start = env.reset(None).expect("a reset in place");
    let target = Simulator::new("8d", None, None)
        .unwrap()
        .operating_state(99)
        .unwrap();
    let whole = (largest_change(&start, &target) / (0.9 * 0.02)).ceil() as usize;
    let stopper = std::thread::spawn(move || {
        let mut server = server;
        std::thread::sleep(Duration::from_millis(300));
        server.stop();
    });
    let e = env
        .step(&target)
        .expect_err("the server went away mid-ramp");
    stopper.join().expect("the stopper");
    let cause = client_error(&e).expect("the client's error");
    assert!(server_lost(cause), "{cause:?}");
    let done = env.ramp_steps().len();
    assert!(
        done > 0 && done < whole,
        "{done} of {whole} steps before the stop"
    );
    // Every step applied on the way was in band: the ramp left the machine at a safe
    // setting when its server went.
    assert!(
        env.ramp_steps()
            .iter()
            .all(|(_, s)| in_band(s.observables[0]))
    );
    // A new server: the client starts where its machine stands, in band, and the ramp
    // goes through.
    let _again = Server::start_with(&run.0, "8d", protect);
    let back = env.reconnect(TIMEOUT).expect("reconnecting");
    assert!(back.is_some(), "the restarted server was not found");
    let here = env.reset(None).expect("a reset in place on the new server");
    assert!(
        in_band(env.read().expect("read").observables[0]),
        "{here:?}"
    );
    env.step(&target).expect("the whole ramp on the new server");
}

#[test]
fn a_refused_or_lost_reset_is_the_servers_typed_error_not_not_reset() {
    let run = Run::new("rerr");
    // Under a change limit a random reset of a machine with a setting cannot be checked:
    // the server refuses every one (ChangeLimited), and any move far from the current
    // setting, the machine's operating setting to start with.
    let mut server = Server::start(&run.0, "8d", Some(1e-6));
    let mut env = RemoteEnv::connect(&run.0, "8d", 1, TIMEOUT, 7).expect("connecting");
    // Every request as sent, so that the server's own refusals come back.
    env.plan_own_moves();
    let first = env
        .reset_to(&[0.0; 8])
        .expect_err("a jump from the operating setting");
    assert!(
        matches!(
            client_error(&first),
            Some(ClientError::Refused {
                status: Status::ChangeLimited,
                ..
            })
        ),
        "{first}"
    );
    let here = env.read().expect("reading the machine").obs;
    let obs = env
        .reset_to(&here)
        .expect("a reset where the machine stands");
    assert_eq!(obs.len(), env.spec().obs_dim);

    // A refused step: the server's status and message, not NotReset.
    let far = env.spec().action_high.clone();
    let e = env.step(&far).expect_err("a step beyond the change limit");
    match client_error(&e) {
        Some(ClientError::Refused {
            status: Status::ChangeLimited,
            what: "step",
            message,
            ..
        }) => assert!(!message.is_empty()),
        other => panic!("expected a ChangeLimited refusal of the step, got {other:?} ({e})"),
    }

    // A refused reset: an error, not an empty observation.
    let e = env
        .reset(Some(3))
        .expect_err("a reset under a change limit");
    assert!(!matches!(e, EnvError::NotReset), "{e}");
    match into_client_error(e) {
        Ok(ClientError::Refused {
            status: Status::ChangeLimited,
            what: "reset",
            ..
        }) => {}
        other => panic!("expected a ChangeLimited refusal of the reset, got {other:?}"),
    }
    // No episode runs after a failed reset: a step is refused here, not sent.
    assert!(matches!(
        env.step(&env.spec().action_low.clone()),
        Err(EnvError::NotReset)
    ));

    // The server gone: the reset says so (timed out or disconnected), typed.
    server.stop();
    let e = env.reset(None).expect_err("a reset with no server");
    let Some(cause) = client_error(&e) else {
        panic!("expected the client's error, got {e:?}");
    };
    assert!(server_lost(cause), "{cause:?}");
    assert!(
        matches!(
            cause,
            ClientError::Disconnected { what: "reset", .. } | ClientError::Timeout { .. }
        ),
        "{cause:?}"
    );
}

/// Collects each transition's energy (observable 0) and action.
struct Energies(Vec<(f64, Vec<f32>)>);

impl lcrl_actor::Adder for Energies {
    type Error = std::convert::Infallible;
    fn add(&mut self, t: &lcrl_actor::TransitionView<'_>) -> Result<(), Self::Error> {
        self.0
            .push((f64::from(t.observables[0]), t.action.to_vec()));
        Ok(())
    }
}

#[test]
fn the_safety_filter_keeps_a_random_explorer_inside_the_interlock() {
    use lcrl_actor::{Actor, Exploration};
    use lcrl_agents::library::{LibraryConfig, PolynomialLibrary};
    use lcrl_agents::safety::{ObservableModel, SafetyFilter, SafetyModel};
    use lcrl_nn::{Activation, Layout, Mlp};

    let run = Run::new("sfilt");
    let _server = Server::start_with(&run.0, "8d", |a| {
        a.max_step_change = Some(0.1);
        a.energy_interlock = Some(0.0);
    });
    // The filter's model: the exact energy equation, as a converged Sparse-LC-TD3 has it,
    // with the band narrowed by a training margin (a target projected onto the model's
    // band edge must not straddle the true one).
    let linac = lcrl_physics::Problem::by_name("8d")
        .unwrap()
        .shipped_table()
        .unwrap();
    let (intercept, coefs) = linac.energy_equation();
    let config = LibraryConfig::cebaf();
    let library = PolynomialLibrary::new(config.clone(), 8, 8).unwrap();
    let weights = library.linear_action_weights(intercept, &coefs).unwrap();
    let mut trips = Vec::new();
    for (id, filtered) in [(1, true), (2, false)] {
        let mut env = RemoteEnv::connect(&run.0, "8d", id, TIMEOUT, 7).expect("connecting");
        env.keep_stopped_ramps();
        let band = env.spec().constraint;
        let margin = 0.02 * (band.upper - band.lower);
        // Every action a warm-up draw, uniform over the box: most targets far out of band.
        let exploration = Exploration {
            warmup: u64::MAX,
            sigma: 0.0,
            decay: 1.0,
            decay_every: 1,
            decades: 0.0,
        };
        let policy = Mlp::new(Layout::mlp(8, &[4], 8, Activation::Tanh).unwrap(), 0);
        let mut actor = Actor::new(policy, exploration, 11);
        if filtered {
            let model = SafetyModel {
                lower: band.lower + margin,
                upper: band.upper - margin,
                model: ObservableModel::Library {
                    config: config.clone(),
                    state_dim: 8,
                    action_dim: 8,
                    weights: weights.clone(),
                },
            };
            actor.set_safety_filter(Some(SafetyFilter::new(model).unwrap()));
        }
        let mut seen = Energies(Vec::new());
        for _ in 0..24 {
            actor.step(&mut env, &mut seen).expect("a step");
        }
        if filtered {
            assert!(
                actor.filtered() >= 12,
                "{} of 24 draws moved",
                actor.filtered()
            );
            for (e, a) in &seen.0 {
                assert!(band.lower <= *e && *e <= band.upper, "{e} MeV at {a:?}");
            }
        }
        trips.push(env.interlock_trips());
    }
    assert_eq!(trips[0], 0, "with the filter");
    assert!(
        trips[1] >= 12,
        "without the filter: {} of 24 tripped",
        trips[1]
    );
}
