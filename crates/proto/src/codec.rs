//! The two encodings.
//!
//! **Binary** (Rust ↔ Rust): `b"MCPW"`, schema version (u16 LE), message kind (u8), then the
//! message as bincode 2.0.1 (serde, standard config, 1 GiB allocation limit). Trailing bytes
//! are an error.
//!
//! **JSON** (for other tools): the message's fields plus `"schema": 1` and `"kind": "<kind>"`.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::msg::*;
use crate::{ProtoError, SCHEMA_VERSION};

const MAGIC: &[u8; 4] = b"MCPW";
const HEADER_LEN: usize = 7;
/// Largest allocation a decoder makes for one message.
const DECODE_LIMIT: usize = 1 << 30;

/// Every message kind, with its stable tag on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum MessageKind {
    PolicySnapshot = 1,
    TrainingMetrics = 2,
    EvalRequest = 3,
    EvalClaim = 4,
    EvalResult = 5,
    TrialSpec = 6,
    LeaseRequest = 7,
    LeaseReply = 8,
    TrialResult = 9,
    SweepProgress = 10,
    Heartbeat = 11,
    ResultAck = 12,
}

impl MessageKind {
    const ALL: [MessageKind; 12] = [
        MessageKind::PolicySnapshot,
        MessageKind::TrainingMetrics,
        MessageKind::EvalRequest,
        MessageKind::EvalClaim,
        MessageKind::EvalResult,
        MessageKind::TrialSpec,
        MessageKind::LeaseRequest,
        MessageKind::LeaseReply,
        MessageKind::TrialResult,
        MessageKind::SweepProgress,
        MessageKind::Heartbeat,
        MessageKind::ResultAck,
    ];

    pub fn name(self) -> &'static str {
        match self {
            MessageKind::PolicySnapshot => "policy_snapshot",
            MessageKind::TrainingMetrics => "training_metrics",
            MessageKind::EvalRequest => "eval_request",
            MessageKind::EvalClaim => "eval_claim",
            MessageKind::EvalResult => "eval_result",
            MessageKind::TrialSpec => "trial_spec",
            MessageKind::LeaseRequest => "lease_request",
            MessageKind::LeaseReply => "lease_reply",
            MessageKind::TrialResult => "trial_result",
            MessageKind::SweepProgress => "sweep_progress",
            MessageKind::Heartbeat => "heartbeat",
            MessageKind::ResultAck => "result_ack",
        }
    }

    pub fn from_tag(tag: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|k| *k as u8 == tag)
    }
}

/// A wire message: its kind and the checks a decoded value must pass.
pub trait Message: Serialize + DeserializeOwned {
    const KIND: MessageKind;

    /// Rejects values that decode but make no sense. Called by every decoder.
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

macro_rules! message {
    ($ty:ident) => {
        impl Message for $ty {
            const KIND: MessageKind = MessageKind::$ty;
        }
    };
    ($ty:ident, validated) => {
        impl Message for $ty {
            const KIND: MessageKind = MessageKind::$ty;
            fn validate(&self) -> Result<(), String> {
                $ty::validate(self)
            }
        }
    };
}

message!(PolicySnapshot, validated);
message!(TrainingMetrics, validated);
message!(EvalRequest, validated);
message!(EvalClaim);
message!(EvalResult, validated);
message!(TrialSpec, validated);
message!(LeaseRequest);
message!(LeaseReply);
message!(TrialResult, validated);
message!(SweepProgress, validated);
message!(Heartbeat);
message!(ResultAck);

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<DECODE_LIMIT>()
}

/// What the first bytes of a binary message say, without decoding its body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvelopeHeader {
    pub schema: u16,
    pub kind: MessageKind,
}

/// Reads the envelope header of a binary message.
pub fn peek_header(bytes: &[u8]) -> Result<EnvelopeHeader, ProtoError> {
    if bytes.len() < HEADER_LEN {
        return Err(ProtoError::NotMcp(format!(
            "{} bytes is shorter than the {HEADER_LEN}-byte header",
            bytes.len()
        )));
    }
    if &bytes[..4] != MAGIC {
        return Err(ProtoError::NotMcp("bad magic".into()));
    }
    let schema = u16::from_le_bytes([bytes[4], bytes[5]]);
    if schema != SCHEMA_VERSION {
        return Err(ProtoError::WrongSchema {
            found: schema,
            expected: SCHEMA_VERSION,
        });
    }
    let kind = MessageKind::from_tag(bytes[6])
        .ok_or_else(|| ProtoError::NotMcp(format!("unknown message kind tag {}", bytes[6])))?;
    Ok(EnvelopeHeader { schema, kind })
}

/// Encodes a message in the binary envelope.
pub fn encode<T: Message>(msg: &T) -> Result<Vec<u8>, ProtoError> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    out.push(T::KIND as u8);
    bincode::serde::encode_into_std_write(msg, &mut out, config()).map_err(|e| {
        ProtoError::Encode {
            kind: T::KIND.name(),
            detail: e.to_string(),
        }
    })?;
    Ok(out)
}

/// Decodes and validates a binary message of kind `T`.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<T, ProtoError> {
    let header = peek_header(bytes)?;
    if header.kind != T::KIND {
        return Err(ProtoError::WrongKind {
            expected: T::KIND.name(),
            found: header.kind.name().to_owned(),
        });
    }
    let body = &bytes[HEADER_LEN..];
    let (msg, used): (T, usize) =
        bincode::serde::decode_from_slice(body, config()).map_err(|e| ProtoError::Malformed {
            kind: T::KIND.name(),
            detail: e.to_string(),
        })?;
    if used != body.len() {
        return Err(ProtoError::Malformed {
            kind: T::KIND.name(),
            detail: format!("{} trailing bytes", body.len() - used),
        });
    }
    msg.validate().map_err(|detail| ProtoError::Invalid {
        kind: T::KIND.name(),
        detail,
    })?;
    Ok(msg)
}

/// Encodes a message as a JSON object with `schema` and `kind` fields.
pub fn encode_json<T: Message>(msg: &T) -> Result<Vec<u8>, ProtoError> {
    let encode_err = |e: serde_json::Error| ProtoError::Encode {
        kind: T::KIND.name(),
        detail: e.to_string(),
    };
    let mut value = serde_json::to_value(msg).map_err(encode_err)?;
    let obj = value.as_object_mut().ok_or_else(|| ProtoError::Encode {
        kind: T::KIND.name(),
        detail: "not a JSON object".into(),
    })?;
    obj.insert("schema".into(), SCHEMA_VERSION.into());
    obj.insert("kind".into(), T::KIND.name().into());
    serde_json::to_vec(&value).map_err(encode_err)
}

/// Decodes and validates a JSON message of kind `T`.
pub fn decode_json<T: Message>(bytes: &[u8]) -> Result<T, ProtoError> {
    let mut value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| ProtoError::NotMcp(format!("not JSON: {e}")))?;
    let obj = value
        .as_object_mut()
        .ok_or_else(|| ProtoError::NotMcp("not a JSON object".into()))?;
    let schema = obj
        .remove("schema")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| ProtoError::NotMcp("no numeric `schema` field".into()))?;
    if schema != u64::from(SCHEMA_VERSION) {
        return Err(ProtoError::WrongSchema {
            found: u16::try_from(schema).unwrap_or(u16::MAX),
            expected: SCHEMA_VERSION,
        });
    }
    let kind = obj.remove("kind");
    let kind = kind.as_ref().and_then(|v| v.as_str()).unwrap_or("<none>");
    if kind != T::KIND.name() {
        return Err(ProtoError::WrongKind {
            expected: T::KIND.name(),
            found: kind.to_owned(),
        });
    }
    let msg: T = serde_json::from_value(value).map_err(|e| ProtoError::Malformed {
        kind: T::KIND.name(),
        detail: e.to_string(),
    })?;
    msg.validate().map_err(|detail| ProtoError::Invalid {
        kind: T::KIND.name(),
        detail,
    })?;
    Ok(msg)
}
