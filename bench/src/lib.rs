//! `hint-bench` as a library: what the end-to-end tests share with the benchmarks.
//! - [`abuse`]: hostile clients (raw HTTP/2 and `hint-client`), for `hint-bench abuse` and the
//!   hostile-client suite of `tests/`.

pub mod abuse;
