//! The framed protocol (PROTOCOL.md): `u32 LE body_len`, then `u32 LE header_len`, a JSON
//! header object with an `op` string, and a raw payload.

use std::io::{self, Read, Write};

use serde_json::{Map, Value};

/// Largest frame either side accepts.
pub const MAX_FRAME: usize = 64 << 20;

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub header: Map<String, Value>,
    pub payload: Vec<u8>,
}

impl Frame {
    pub fn op(&self) -> &str {
        self.header.get("op").and_then(Value::as_str).unwrap_or("")
    }
}

/// Why a frame could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The stream ended cleanly between frames.
    #[error("end of stream")]
    Eof,
    #[error("malformed frame: {0}")]
    Malformed(String),
    #[error("read failed: {0}")]
    Io(#[from] io::Error),
}

fn read_exact_or_eof(r: &mut impl Read, buf: &mut [u8]) -> Result<bool, FrameError> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) if filled == 0 => return Ok(false),
            Ok(0) => {
                return Err(FrameError::Malformed(format!(
                    "stream ended inside a frame ({filled} of {} bytes)",
                    buf.len()
                )));
            }
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(true)
}

/// Reads one frame.
pub fn read_frame(r: &mut impl Read) -> Result<Frame, FrameError> {
    let mut len = [0u8; 4];
    if !read_exact_or_eof(r, &mut len)? {
        return Err(FrameError::Eof);
    }
    let body_len = u32::from_le_bytes(len) as usize;
    if !(4..=MAX_FRAME).contains(&body_len) {
        return Err(FrameError::Malformed(format!(
            "frame length {body_len} outside [4, {MAX_FRAME}]"
        )));
    }
    let mut body = vec![0u8; body_len];
    if !read_exact_or_eof(r, &mut body)? {
        return Err(FrameError::Malformed(
            "stream ended after a frame length".into(),
        ));
    }
    let header_len = u32::from_le_bytes([body[0], body[1], body[2], body[3]]) as usize;
    if header_len > body_len - 4 {
        return Err(FrameError::Malformed(format!(
            "header length {header_len} exceeds the {body_len}-byte frame"
        )));
    }
    let header: Value = serde_json::from_slice(&body[4..4 + header_len])
        .map_err(|e| FrameError::Malformed(format!("header is not JSON: {e}")))?;
    let Value::Object(header) = header else {
        return Err(FrameError::Malformed("header is not a JSON object".into()));
    };
    if !header.get("op").is_some_and(Value::is_string) {
        return Err(FrameError::Malformed("header has no string `op`".into()));
    }
    body.drain(..4 + header_len);
    Ok(Frame {
        header,
        payload: body,
    })
}

/// Writes one frame and flushes.
pub fn write_frame(w: &mut impl Write, header: &Value, payload: &[u8]) -> io::Result<()> {
    let h = serde_json::to_vec(header)?;
    let body_len = 4 + h.len() + payload.len();
    if body_len > MAX_FRAME {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("frame of {body_len} bytes exceeds {MAX_FRAME}"),
        ));
    }
    let mut buf = Vec::with_capacity(4 + body_len);
    buf.extend_from_slice(&(body_len as u32).to_le_bytes());
    buf.extend_from_slice(&(h.len() as u32).to_le_bytes());
    buf.extend_from_slice(&h);
    buf.extend_from_slice(payload);
    w.write_all(&buf)?;
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn encoded(header: &Value, payload: &[u8]) -> Vec<u8> {
        let mut v = Vec::new();
        write_frame(&mut v, header, payload).unwrap();
        v
    }

    #[test]
    fn round_trip() {
        let bytes = encoded(&json!({"op": "step", "x": 1}), &[1, 2, 3]);
        let f = read_frame(&mut bytes.as_slice()).unwrap();
        assert_eq!(f.op(), "step");
        assert_eq!(f.payload, vec![1, 2, 3]);
    }

    #[test]
    fn malformed_frames_are_typed_errors() {
        let good = encoded(&json!({"op": "x"}), b"abc");
        // Clean EOF between frames.
        assert!(matches!(
            read_frame(&mut [].as_slice()),
            Err(FrameError::Eof)
        ));
        // Every truncation is malformed, never a panic.
        for cut in 1..good.len() {
            assert!(matches!(
                read_frame(&mut &good[..cut]),
                Err(FrameError::Malformed(_))
            ));
        }
        // Absurd length.
        let huge = (u32::MAX).to_le_bytes();
        assert!(matches!(
            read_frame(&mut huge.as_slice()),
            Err(FrameError::Malformed(_))
        ));
        // Header length beyond the frame.
        let mut bad = good.clone();
        bad[4..8].copy_from_slice(&1000u32.to_le_bytes());
        assert!(matches!(
            read_frame(&mut bad.as_slice()),
            Err(FrameError::Malformed(_))
        ));
        // Not JSON / not an object / no op.
        for h in [&b"{nope"[..], b"[1,2]", b"{\"x\":1}"] {
            let mut v = Vec::new();
            v.extend_from_slice(&((4 + h.len()) as u32).to_le_bytes());
            v.extend_from_slice(&(h.len() as u32).to_le_bytes());
            v.extend_from_slice(h);
            assert!(matches!(
                read_frame(&mut v.as_slice()),
                Err(FrameError::Malformed(_))
            ));
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..5000 {
            let len = (state % 64) as usize;
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    state as u8
                })
                .collect();
            let _ = read_frame(&mut bytes.as_slice());
        }
    }
}
