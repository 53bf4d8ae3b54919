//! Validated identifiers that become segments of Zenoh key expressions.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Longest identifier accepted, in bytes.
pub const MAX_ID_LEN: usize = 64;

/// Why a string is not a valid camera, expert or view id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    #[error("{kind} id is empty")]
    Empty { kind: &'static str },
    #[error("{kind} id is {len} bytes, longer than the limit of {MAX_ID_LEN}: {id:?}")]
    TooLong {
        kind: &'static str,
        len: usize,
        id: String,
    },
    #[error(
        "{kind} id contains {ch:?}, which is not allowed (no key-expression metacharacters `/ * $ ? #`, no whitespace or control characters): {id:?}"
    )]
    BadChar {
        kind: &'static str,
        ch: char,
        id: String,
    },
}

/// Checks that `id` can stand alone as one segment of a key expression.
pub fn validate_id(kind: &'static str, id: &str) -> Result<(), IdError> {
    if id.is_empty() {
        return Err(IdError::Empty { kind });
    }
    if id.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            kind,
            len: id.len(),
            id: id.chars().take(MAX_ID_LEN).collect(),
        });
    }
    if let Some(ch) = id
        .chars()
        .find(|c| matches!(c, '/' | '*' | '$' | '?' | '#') || c.is_whitespace() || c.is_control())
    {
        return Err(IdError::BadChar {
            kind,
            ch,
            id: id.to_owned(),
        });
    }
    Ok(())
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident, $kind:literal) => {
        $(#[$doc])*
        #[derive(Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            /// Validates and wraps `id`.
            pub fn new(id: impl Into<String>) -> Result<Self, IdError> {
                let id = id.into();
                validate_id($kind, &id)?;
                Ok(Self(id))
            }

            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl TryFrom<String> for $name {
            type Error = IdError;
            fn try_from(id: String) -> Result<Self, IdError> {
                Self::new(id)
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(id: &str) -> Result<Self, IdError> {
                Self::new(id)
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                fmt::Debug::fmt(&self.0, f)
            }
        }
    };
}

id_type!(
    /// A camera host's id: the `<camera>` segment of `cams/<camera>/rgbd`.
    CameraId,
    "camera"
);
id_type!(
    /// An observed expert's id: the `<expert>` segment of `mvsa/trajectory/<expert>`.
    ExpertId,
    "expert"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_plain_ids() {
        for id in ["front", "cam-1", "top_down", "Kinect.V2", "é"] {
            assert_eq!(CameraId::new(id).map(|c| c.to_string()), Ok(id.to_owned()));
        }
    }

    #[test]
    fn rejects_metacharacters_whitespace_and_empty() {
        for bad in [
            "", "a/b", "*", "a**", "$x", "q?", "#1", "a b", "tab\t", "nl\n",
        ] {
            assert!(CameraId::new(bad).is_err(), "{bad:?} accepted");
        }
        let long = "x".repeat(MAX_ID_LEN + 1);
        assert!(matches!(ExpertId::new(long), Err(IdError::TooLong { .. })));
        assert!(ExpertId::new("x".repeat(MAX_ID_LEN)).is_ok());
    }

    #[test]
    fn error_names_the_problem() {
        let err = CameraId::new("a/b").unwrap_err().to_string();
        assert!(err.contains("'/'") && err.contains("camera"), "{err}");
    }

    #[test]
    fn serde_validates() {
        let ok: CameraId = serde_json::from_str("\"side\"").unwrap();
        assert_eq!(ok.as_str(), "side");
        assert!(serde_json::from_str::<CameraId>("\"si/de\"").is_err());
    }
}
