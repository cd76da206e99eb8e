//! `hint-server`: HInt's planning service. [`service`] wraps the planning engine
//! (`hint-engine`: evaluators, planners, rewards, packed models) in gRPC: validation, bounded
//! admission, the deadline-aware batcher, health, reflection, metrics, reload and graceful
//! shutdown, TLS and credentials ([`service::auth`]). [`certs`] makes certificates for local use.
//! The `hint-server` binary runs it.

pub mod certs;
pub mod service;
