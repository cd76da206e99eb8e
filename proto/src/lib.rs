//! `hint-proto`: the generated wire types and gRPC stubs of `hint.planner.v1`
//! (`proto/planner.proto`), shared by the server and the thin clients. Generated code is fenced
//! in [`v1`]; nothing here depends on burn or wgpu.

/// `hint.planner.v1`, generated from `planner.proto`.
#[allow(missing_docs, unused_qualifications, clippy::all, reason = "generated code")]
pub mod v1 {
    tonic::include_proto!("hint.planner.v1");
}

/// The encoded file descriptor set of `planner.proto` (for gRPC reflection).
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/planner_descriptor.bin"));

pub use v1::planner_client::PlannerClient;
/// The service trait tonic generates for `hint.planner.v1.Planner`, named apart from the
/// planning engine's `Planner` (an optimiser): this one is the RPC surface.
pub use v1::planner_server::{Planner as PlannerRpc, PlannerServer};
