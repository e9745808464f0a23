//! The env-server as a library: the request logic and machine protection that `env-server
//! serve` runs behind iceoryx2, and the conformance kit that checks any env-server against
//! the protocol. The binary (`main.rs`) is a thin command line on top.
//!
//! Within lcrl it depends on `lcrl-physics` and `lcrl-proto` only.

pub mod conformance;
pub mod protection;
pub mod serve;
pub mod simulator;
