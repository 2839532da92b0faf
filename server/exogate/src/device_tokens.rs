//! Per-device tokens: the middle ground between mTLS (a certificate per device) and nothing.
//!
//! Without mTLS any client that reaches the gRPC port can open a stream under any device id, and
//! so take that device's A/B arm, its telemetry key and its dashboard line. With
//! `--device-tokens FILE` every `Gate/Stream` must carry the metadata
//! `x-exogate-device-token: <token>` whose SHA-256 is the one listed for its `Open.device_id`.
//!
//! The file holds one device a line, `<device_id> <sha256 hex of the token>`; blank lines and
//! `#` comments are allowed. Only hashes are stored, compared in constant time; tokens are never
//! logged.

use std::collections::HashMap;
use std::path::Path;

use sha2::{Digest, Sha256};

/// The gRPC metadata key a device's token travels in.
pub const METADATA_KEY: &str = "x-exogate-device-token";

/// Why a stream's token was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenDenied {
    /// No token was sent (UNAUTHENTICATED).
    Missing,
    /// A token was sent but it is not this device's, or the device is not listed
    /// (PERMISSION_DENIED).
    Wrong,
}

#[derive(Clone, PartialEq, Eq)]
pub struct DeviceTokens {
    hashes: HashMap<String, [u8; 32]>,
}

impl std::fmt::Debug for DeviceTokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeviceTokens")
            .field("devices", &self.hashes.len())
            .finish()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("cannot read the device token file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("device token file line {line}: {why}")]
    Line { line: usize, why: String },
}

impl DeviceTokens {
    pub fn from_file(path: &Path) -> Result<Self, TokenFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenFileError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text)
    }

    pub fn parse(text: &str) -> Result<Self, TokenFileError> {
        let mut hashes = HashMap::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let bad = |why: String| TokenFileError::Line { line: i + 1, why };
            let mut parts = line.split_whitespace();
            let (Some(device), Some(hex), None) = (parts.next(), parts.next(), parts.next()) else {
                return Err(bad(
                    "expected `<device_id> <sha256 hex of the token>`".into()
                ));
            };
            let hash = parse_hex32(hex)
                .ok_or_else(|| bad(format!("{hex:?} is not 64 hex digits (a SHA-256)")))?;
            if hashes.insert(device.to_string(), hash).is_some() {
                return Err(bad(format!("device {device:?} is listed twice")));
            }
        }
        Ok(Self { hashes })
    }

    pub fn len(&self) -> usize {
        self.hashes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.hashes.is_empty()
    }

    /// Checks the token a stream presented for `device_id`.
    pub fn check(&self, device_id: &str, token: Option<&[u8]>) -> Result<(), TokenDenied> {
        let token = token.ok_or(TokenDenied::Missing)?;
        let got: [u8; 32] = Sha256::digest(token).into();
        // Compare against a fixed hash for unknown devices too, so that the time does not tell
        // which ids are listed.
        let want = self.hashes.get(device_id).copied();
        let same = constant_time_eq(&got, &want.unwrap_or([0xff; 32]));
        if want.is_some() && same {
            Ok(())
        } else {
            Err(TokenDenied::Wrong)
        }
    }
}

fn parse_hex32(s: &str) -> Option<[u8; 32]> {
    let b = s.as_bytes();
    if b.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, pair) in b.chunks_exact(2).enumerate() {
        let hi = (pair[0] as char).to_digit(16)?;
        let lo = (pair[1] as char).to_digit(16)?;
        out[i] = (hi * 16 + lo) as u8;
    }
    Some(out)
}

fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(token: &str) -> String {
        Sha256::digest(token.as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }

    #[test]
    fn a_listed_device_needs_its_own_token() {
        let text = format!(
            "# lab fleet\n\nexo-1 {}\nexo-2 {}  # second boot\n",
            hex("secret-one"),
            hex("secret-two").to_uppercase()
        );
        let t = DeviceTokens::parse(&text).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(t.len(), 2);
        assert_eq!(t.check("exo-1", Some(b"secret-one")), Ok(()));
        assert_eq!(t.check("exo-2", Some(b"secret-two")), Ok(()));
        assert_eq!(
            t.check("exo-1", Some(b"secret-two")),
            Err(TokenDenied::Wrong)
        );
        assert_eq!(
            t.check("exo-3", Some(b"secret-one")),
            Err(TokenDenied::Wrong)
        );
        assert_eq!(t.check("exo-1", None), Err(TokenDenied::Missing));
        assert!(
            !format!("{t:?}").contains(&hex("secret-one")),
            "hashes are not printed"
        );
    }

    #[test]
    fn malformed_files_say_which_line() {
        for (text, line) in [
            ("exo-1\n", 1),
            ("exo-1 abc\n", 1),
            (&*format!("exo-1 {}\nexo-1 {}\n", hex("a"), hex("b")), 2),
            (&*format!("exo-1 {} extra\n", hex("a")), 1),
        ] {
            match DeviceTokens::parse(text) {
                Err(TokenFileError::Line { line: l, .. }) => assert_eq!(l, line, "{text}"),
                other => panic!("{text}: {other:?}"),
            }
        }
    }
}
