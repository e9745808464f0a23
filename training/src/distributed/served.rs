//! Evaluations on the run's env-server (`--evaluate-on env-server`): the evaluation's own
//! machine, and what to do when the server goes away mid-evaluation.

use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use lcrl_actor::remote::{Rejoin, RemoteEnv, server_lost};
use lcrl_physics::{Env, EnvError, EnvSpec, Step};
use lcrl_proto::{ClientError, Status, Termination};

use crate::config::TrainConfig;
use crate::run::TrainError;

use super::{
    DistributedError, DistributedOptions, EVALUATION_ACTOR_ID, EVALUATION_RESTARTS,
    RECONNECT_SLICE, client_cause,
};

/// The evaluation's env-server machine (`--evaluate-on env-server`), shared by the scorer,
/// which resets and steps it as its [`Env`], and the training loop, which recovers it after
/// a failure. Both are on the training thread, which holds the connection ([`RemoteEnv`]
/// keeps it thread-local); the mutex only makes the shared handle `Send`, as `Env` must be.
#[derive(Clone)]
pub(super) struct ServedEvaluation {
    pub(super) env: Arc<Mutex<RemoteEnv>>,
    /// The server's spec, checked against the model by the handshake (and again against a
    /// restarted server's by [`RemoteEnv::reconnect`]).
    pub(super) spec: EnvSpec,
}

impl ServedEvaluation {
    pub(super) fn connect(
        options: &DistributedOptions,
        cfg: &TrainConfig,
    ) -> Result<Self, DistributedError> {
        // Every evaluation resets with its own seeds (`eval.seed + i`, as on the model), so
        // the first seed is never used; the evaluation's is the natural one.
        let env = RemoteEnv::connect(
            &options.run,
            &cfg.problem,
            EVALUATION_ACTOR_ID,
            options.timeout,
            cfg.eval.seed,
        )?;
        Ok(Self {
            spec: env.spec().clone(),
            env: Arc::new(Mutex::new(env)),
        })
    }

    pub(super) fn lock(&self) -> MutexGuard<'_, RemoteEnv> {
        // A panic elsewhere cannot leave the connection half-changed for a caller here.
        self.env.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// After the evaluation at `step` failed with `error`: `Ok(())` to score it again from
    /// its first configuration, or the error to end the run with.
    ///
    /// - Not a failure of the connection ([`client_cause`]): `error` is the learner's own.
    /// - A lost env-server (killed, restarting, not answering): wait for it to come back,
    ///   as actors do, for up to the learner's timeout, then run the whole evaluation again:
    ///   a half-scored evaluation is no evaluation, and against a simulator the restarted
    ///   one gives the same numbers (the seeds are the evaluation's own). An episode voided
    ///   by the server's watchdog is restarted the same way. (A request in flight to a
    ///   server killed outright is given up only after the round-trip timeout, the
    ///   learner's timeout too; a stopped server is noticed at once.) At most
    ///   [`EVALUATION_RESTARTS`] restarts per evaluation; then [`DistributedError::Evaluation`].
    /// - Any other refusal (machine protection refused the policy's action, a protocol
    ///   error): the machine's answer to this policy, which a retry would only repeat, so
    ///   [`DistributedError::Evaluation`] at once. The run's checkpoints remain for a resume.
    /// - SIGINT/SIGTERM while waiting: [`DistributedError::Interrupted`], without a
    ///   checkpoint of this step (its evaluation is missing; the previous one is on disk).
    pub(super) fn recover(
        &self,
        error: TrainError,
        step: u64,
        restarts: &mut u32,
        options: &DistributedOptions,
        cfg: &TrainConfig,
        termination: Termination,
    ) -> Result<(), DistributedError> {
        let cause = client_cause(error)?;
        let mut env = self.lock();
        let failed = |cause: ClientError, outcome: String| DistributedError::Evaluation {
            step,
            problem: cfg.problem.clone(),
            run: options.run.to_string(),
            cause: Box::new(cause),
            outcome,
        };
        let voided = matches!(
            &cause,
            ClientError::Refused {
                status: Status::WatchdogRestored,
                ..
            }
        );
        if !server_lost(&cause) && !voided {
            return Err(failed(
                cause,
                "not retried: the server refused the policy's own request".into(),
            ));
        }
        if *restarts >= EVALUATION_RESTARTS {
            return Err(failed(
                cause,
                format!("given up after restarting the evaluation {EVALUATION_RESTARTS} times"),
            ));
        }
        *restarts += 1;
        if voided {
            tracing::warn!("evaluation at step {step}: {cause}; scoring it again");
            return Ok(());
        }
        tracing::warn!(
            "evaluation at step {step}: env-server {} of run {} lost ({cause}); waiting up to \
             {:?} for it to come back",
            cfg.problem,
            options.run,
            options.timeout
        );
        let rejoined = env.rejoin(
            Some(options.timeout),
            RECONNECT_SLICE,
            || Ok(!termination.requested()),
            |rest| {
                std::thread::sleep(rest);
                true
            },
        )?;
        match rejoined {
            Rejoin::Back {
                server_instance,
                after,
            } => {
                tracing::info!(
                    "env-server {} of run {} back after {:.1} s (server instance \
                     {server_instance:#018x}); scoring the evaluation at step {step} again",
                    cfg.problem,
                    options.run,
                    after.as_secs_f64(),
                );
                Ok(())
            }
            Rejoin::GaveUp => Err(failed(
                cause,
                format!(
                    "no env-server came back within {:?} (the learner's timeout)",
                    options.timeout
                ),
            )),
            Rejoin::Stopped => Err(DistributedError::Interrupted {
                step,
                checkpointed: false,
            }),
        }
    }
}

impl Env for ServedEvaluation {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.lock().reset(seed)
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
        self.lock().reset_to(state)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.lock().step(action)
    }
}
