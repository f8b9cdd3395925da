//! Wire types of the mcp service.
//!
//! This crate is the only place that defines what crosses a process boundary: every message
//! type ([`msg`]), every key expression ([`keys`]) and both encodings ([`codec`]):
//!
//! * Rust ↔ Rust payloads (policy snapshots, leases, …) are bincode 2.0.1 over serde, wrapped
//!   in an envelope that carries a magic, the [`SCHEMA_VERSION`] and the message kind.
//! * Payloads meant for other tools (training metrics, evaluation results, heartbeats) are
//!   JSON objects with `schema` and `kind` fields, readable from any language.
//!
//! Decoding never panics: garbage, a wrong version, a wrong kind or nonsense values (NaN
//! success rates, mismatched shapes) come back as [`ProtoError`].

pub mod codec;
pub mod keys;
pub mod msg;

pub use codec::{
    EnvelopeHeader, Message, MessageKind, decode, decode_json, encode, encode_json, peek_header,
};
pub use keys::{Id, IdError};
pub use msg::*;

/// Version of every message layout and key expression in this crate. Bump it on any change
/// that an older peer could misread; peers with another version reject the message.
/// v2: policy heads in `PolicyArch`; both evaluation modes in `EvalResult`.
/// v3: the mixture of iterates (`PolicySnapshot.mixture`, `EvalResult.mixture`).
/// v4: scoring by return for tasks without a success flag (`EvalResult.score_by`,
/// `TrialOutcome::Done.score_by`).
pub const SCHEMA_VERSION: u16 = 4;

/// Errors from decoding or validating a wire message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProtoError {
    #[error("not an mcp message: {0}")]
    NotMcp(String),
    #[error("schema version {found} is not supported (this build speaks {expected})")]
    WrongSchema { found: u16, expected: u16 },
    #[error("expected a `{expected}` message, got `{found}`")]
    WrongKind {
        expected: &'static str,
        found: String,
    },
    #[error("malformed `{kind}` message: {detail}")]
    Malformed { kind: &'static str, detail: String },
    #[error("invalid `{kind}` message: {detail}")]
    Invalid { kind: &'static str, detail: String },
    #[error("cannot encode `{kind}` message: {detail}")]
    Encode { kind: &'static str, detail: String },
}
