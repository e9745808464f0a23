//! The actor's side of the safety filter: the newest model of the constrained observable
//! the learner published (`lcrl_agents::safety`), turned into the filter the [`Actor`]
//! applies to its targets.
//!
//! The filter is on where the env-server advertises an energy interlock (a move it expects
//! out of band would trip it) and the learner's agent has a model (LC-TD3, Sparse-LC-TD3,
//! once fitted); `actor --no-safety-filter` turns it off.
//!
//! [`Actor`]: crate::Actor

use lcrl_agents::safety::{SafetyFilter, SafetyModel};
use lcrl_proto::iceoryx2::port::subscriber::Subscriber;
use lcrl_proto::iceoryx2::prelude::Node;
use lcrl_proto::iceoryx2::prelude::ipc::Service as Ipc;
use lcrl_proto::runtime::{self, RUNTIME_VERSION, RuntimeServiceNames, SafetyModelHeader};
use tracing::warn;

use crate::remote::RemoteError;

/// The learner's safety models, newest first.
pub struct SafetyModels {
    subscriber: Subscriber<Ipc, [u8], SafetyModelHeader>,
    /// Version of the last model taken (or refused).
    version: Option<u64>,
}

impl SafetyModels {
    pub fn subscribe(node: &Node<Ipc>, names: &RuntimeServiceNames) -> Result<Self, RemoteError> {
        let service = runtime::safety_model_service(node, names)?;
        Ok(Self {
            subscriber: runtime::safety_model_subscriber(&service)?,
            version: None,
        })
    }

    /// The filter of the newest model published since the last call, if any. The model is
    /// another process's message: one that does not decode, or does not describe a model
    /// of `state_dim` state and `action_dim` action components, is logged and skipped (the
    /// filter in use stays), never trusted.
    pub fn newest(
        &mut self,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Option<SafetyFilter>, RemoteError> {
        let mut newest = None;
        while let Some(sample) = self.subscriber.receive().map_err(|e| {
            RemoteError::Runtime(runtime::RuntimeError::Ipc {
                during: "receiving a safety model".into(),
                reason: format!("{e:?}"),
            })
        })? {
            newest = Some(sample);
        }
        let Some(sample) = newest else {
            return Ok(None);
        };
        let header = *sample.user_header();
        if self.version == Some(header.version) {
            return Ok(None);
        }
        self.version = Some(header.version);
        if header.protocol_version != RUNTIME_VERSION {
            warn!(
                "safety model of version {} speaks runtime protocol {}, this actor {RUNTIME_VERSION}: skipped",
                header.version, header.protocol_version
            );
            return Ok(None);
        }
        let filter = SafetyModel::from_bytes(sample.payload()).and_then(SafetyFilter::new);
        match filter {
            Ok(filter) if filter.dims() == (state_dim, action_dim) => Ok(Some(filter)),
            Ok(filter) => {
                warn!(
                    "safety model of version {}: a model of {:?} (state, action) components, \
                     the env has ({state_dim}, {action_dim}): skipped",
                    header.version,
                    filter.dims()
                );
                Ok(None)
            }
            Err(e) => {
                warn!("safety model of version {}: {e}: skipped", header.version);
                Ok(None)
            }
        }
    }
}
