//! A million random actions, NaN, ±∞ and huge values included, through machine protection
//! (in-process): no cavity ever leaves its gradient range, every refusal is the right one,
//! and nothing panics. Then a million random requests through the whole request logic.

use std::time::Instant;

use lcrl_env_server::protection::{DEFAULT_TOLERANCE, Protection, Refusal};
use lcrl_env_server::serve::{EnvService, ServiceConfig};
use lcrl_env_server::simulator::Simulator;
use lcrl_physics::problem::Problem;
use lcrl_proto::{EnvRequest, Envelope, MAX_DIM, PROTOCOL_VERSION, RequestKind, Status};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One action component: mostly ordinary, often nasty.
fn component(rng: &mut ChaCha8Rng) -> f64 {
    match rng.random_range(0..12) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => rng.random_range(-1e300..1e300),
        4 => {
            if rng.random_bool(0.5) {
                f64::MAX
            } else {
                f64::MIN
            }
        }
        // Just outside the bounds: inside and outside the tolerance.
        5 => 1.0 + rng.random_range(-3.0..3.0) * DEFAULT_TOLERANCE,
        6 => -1.0 + rng.random_range(-3.0..3.0) * DEFAULT_TOLERANCE,
        7 => {
            if rng.random_bool(0.5) {
                f64::MIN_POSITIVE / 2.0
            } else {
                -0.0
            }
        }
        8 => rng.random_range(-3.0..3.0),
        _ => rng.random_range(-1.0..=1.0),
    }
}

/// An action that is usually clean, so that accepted actions are common too.
fn action(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    let dirty = rng.random_bool(0.5);
    (0..n)
        .map(|_| {
            if dirty && rng.random_bool(2.0 / n as f64) {
                component(rng)
            } else {
                rng.random_range(-1.0..=1.0)
            }
        })
        .collect()
}

/// What the rules say about `a`, worked out here independently of `Protection::check`.
fn expected_refusal(a: &[f64], tol: f64) -> Option<Status> {
    if a.iter().any(|x| !x.is_finite()) {
        Some(Status::NonFiniteAction)
    } else if a.iter().any(|&x| x < -1.0 - tol || x > 1.0 + tol) {
        Some(Status::OutOfRangeAction)
    } else {
        None
    }
}

#[test]
fn a_million_random_actions_never_put_a_cavity_outside_its_bounds() {
    let problem = Problem::by_name("north-linac").unwrap();
    let linac = problem.shipped_table().unwrap();
    let n = linac.len();
    let protection = Protection::new(vec![-1.0; n], vec![1.0; n], DEFAULT_TOLERANCE, None).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let (mut accepted, mut refused) = (0u64, 0u64);
    let start = Instant::now();
    for _ in 0..1_000_000 {
        let a = action(&mut rng, n);
        match protection.check(&a, None) {
            Ok(applied) => {
                assert_eq!(
                    expected_refusal(&a, DEFAULT_TOLERANCE),
                    None,
                    "{a:?} should be refused"
                );
                accepted += 1;
                for (i, (cavity, &x)) in linac.cavities.iter().zip(&applied).enumerate() {
                    assert!((-1.0..=1.0).contains(&x), "action[{i}] = {x} applied");
                    // The gradient the simulator sets, computed here from the spec's map.
                    let (lo, hi) = (cavity.min_gradient(), cavity.max_gradient());
                    let g = (x + 1.0) / 2.0 * (hi - lo) + lo;
                    assert!(
                        g >= lo && g <= hi,
                        "cavity {i}: G = {g} outside [{lo}, {hi}]"
                    );
                    assert_eq!(cavity.gradient_from_action(x).to_bits(), g.to_bits());
                }
            }
            Err(refusal) => {
                refused += 1;
                assert_eq!(
                    Some(refusal.status()),
                    expected_refusal(&a, DEFAULT_TOLERANCE),
                    "{refusal}"
                );
                if let Refusal::NonFinite { index, .. } | Refusal::OutOfRange { index, .. } =
                    refusal
                {
                    assert!(index < n);
                }
            }
        }
    }
    // The bounds themselves, exactly, for every cavity of every problem: the clamped
    // extremes are where rounding could push a gradient past its range.
    for problem in lcrl_physics::problem::PROBLEMS {
        for cavity in &problem.shipped_table().unwrap().cavities {
            assert_eq!(
                cavity.gradient_from_action(1.0),
                cavity.max_gradient(),
                "{}",
                problem.name
            );
            assert_eq!(
                cavity.gradient_from_action(-1.0),
                cavity.min_gradient(),
                "{}",
                problem.name
            );
        }
    }
    // Both branches were exercised in earnest.
    assert!(
        accepted > 200_000 && refused > 200_000,
        "accepted {accepted}, refused {refused}"
    );
    eprintln!("1e6 actions through protection in {:?}", start.elapsed());
}

#[test]
fn a_million_random_requests_never_crash_the_request_logic() {
    let simulator = Simulator::new("8d", None, None).unwrap();
    let linac = Problem::by_name("8d").unwrap().shipped_table().unwrap();
    let (e_min, e_max): (f64, f64) = linac
        .cavities
        .iter()
        .map(|c| (c.energy(c.min_gradient()), c.energy(c.max_gradient())))
        .fold((0.0, 0.0), |(a, b), (lo, hi)| (a + lo, b + hi));
    let config = ServiceConfig {
        max_step_change: Some(1.5),
        max_actors: 8,
        ..ServiceConfig::default()
    };
    let mut service = EnvService::new(simulator, config, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut sequences = [0u64; 9];
    let mut episodes = [0u64; 9];
    let (mut ok_steps, mut refusals) = (0u64, 0u64);
    let now = Instant::now();
    for _ in 0..1_000_000 {
        let actor = rng.random_range(0..9usize);
        // Mostly well-formed; sometimes every field is garbage.
        let garbage = rng.random_bool(0.02);
        let kind = match rng.random_range(0..20) {
            0 => RequestKind::Reset as u32,
            1 => RequestKind::ResetTo as u32,
            2 if garbage => rng.random(),
            _ => RequestKind::Step as u32,
        };
        sequences[actor] += 1;
        // Steps carry the actor's accepted episode; a reset proposes the next one.
        let episode = episodes[actor] + u64::from(kind != RequestKind::Step as u32);
        let mut envelope =
            Envelope::request(RequestKind::Step, actor as u64, episode, sequences[actor]);
        envelope.kind = kind;
        if garbage {
            envelope.protocol_version = if rng.random_bool(0.5) {
                rng.random()
            } else {
                PROTOCOL_VERSION
            };
            envelope.sequence = rng.random();
            envelope.episode_id = rng.random();
        }
        let len = if garbage {
            rng.random_range(0..=MAX_DIM + 3)
        } else {
            8
        };
        let mut request = EnvRequest::new(envelope);
        let values: Vec<f64> = if kind == RequestKind::ResetTo as u32 {
            (0..len.min(MAX_DIM))
                .map(|_| rng.random_range(-1.02..1.02))
                .collect()
        } else if len == 8 {
            action(&mut rng, 8)
        } else {
            (0..len.min(MAX_DIM)).map(|_| component(&mut rng)).collect()
        };
        request.values[..values.len()].copy_from_slice(&values);
        request.len = len as u32;
        if kind == RequestKind::Reset as u32 {
            request.has_seed = rng.random_range(0..2);
            request.seed = rng.random();
        }
        let response = service.handle(&request, now);
        let status = Status::from_code(response.status).expect("a known status code");
        assert_eq!(
            (response.envelope.actor_id, response.envelope.sequence),
            (request.envelope.actor_id, request.envelope.sequence)
        );
        if status != Status::Ok {
            refusals += 1;
            continue;
        }
        if kind != RequestKind::Step as u32 {
            episodes[actor] = response.envelope.episode_id;
            sequences[actor] = sequences[actor].max(response.envelope.sequence);
        }
        if kind == RequestKind::Step as u32 {
            ok_steps += 1;
            let obs = &response.obs[..response.obs_len as usize];
            assert!(obs.iter().all(|x| (-1.0..=1.0).contains(x)), "{obs:?}");
            let energy = response.observables[0];
            assert!(
                energy >= e_min - 1e-9 && energy <= e_max + 1e-9,
                "E = {energy} outside [{e_min}, {e_max}]"
            );
            let input = &request.values[..8];
            assert!(
                input
                    .iter()
                    .all(|x| x.is_finite() && x.abs() <= 1.0 + DEFAULT_TOLERANCE),
                "{input:?} accepted"
            );
        }
    }
    let status = service.status(now);
    assert_eq!(status.steps_served, ok_steps);
    assert_eq!(status.refusals(), refusals);
    assert!(
        ok_steps > 100_000 && refusals > 100_000,
        "ok {ok_steps}, refused {refusals}: {status:?}"
    );
}
