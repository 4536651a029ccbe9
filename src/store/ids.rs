//! Identifiers of stored things.
//!
//! Robot ids are slugs a client chooses (`^[a-z0-9][a-z0-9-]{0,62}$`) or that are made from the
//! robot's name; plan, dataset and job ids are generated: a prefix, the creation time in
//! milliseconds and random bits, all hex (`plan_0193c5a1f0e2_7f3a9c01d2e4b5a6`), so ids sort
//! roughly by creation time and never collide in practice.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

use super::time::now_ms;

/// The longest robot id.
pub const MAX_ROBOT_ID_LEN: usize = 63;
/// What [`RobotId::parse`] accepts, as a regular expression (the OpenAPI document's `pattern`).
pub const ROBOT_ID_PATTERN: &str = "^[a-z0-9][a-z0-9-]{0,62}$";

/// A robot id: a slug of 1 to 63 characters `a-z`, `0-9` and `-`, starting with a letter or digit.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct RobotId(String);

/// Why a text is not a robot id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{0:?} is not a robot id: use 1 to 63 characters a-z, 0-9 and '-', starting with a letter or digit"
)]
pub struct InvalidRobotId(pub String);

impl RobotId {
    /// Parses a client-chosen id.
    pub fn parse(text: &str) -> Result<Self, InvalidRobotId> {
        let bytes = text.as_bytes();
        let ok = !bytes.is_empty()
            && bytes.len() <= MAX_ROBOT_ID_LEN
            && (bytes[0].is_ascii_lowercase() || bytes[0].is_ascii_digit())
            && bytes
                .iter()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || *b == b'-');
        if ok {
            Ok(Self(text.to_owned()))
        } else {
            Err(InvalidRobotId(text.to_owned()))
        }
    }

    /// Makes a slug from a robot's name: lower case, every run of other characters becomes one
    /// `-`, trimmed to 63 characters; `robot` when nothing is left.
    pub fn from_name(name: &str) -> Self {
        let mut slug = String::with_capacity(name.len().min(MAX_ROBOT_ID_LEN));
        for c in name.chars().flat_map(char::to_lowercase) {
            if c.is_ascii_lowercase() || c.is_ascii_digit() {
                slug.push(c);
            } else if !slug.is_empty() && !slug.ends_with('-') {
                slug.push('-');
            }
            if slug.len() >= MAX_ROBOT_ID_LEN {
                break;
            }
        }
        let slug = slug.trim_end_matches('-');
        if slug.is_empty() {
            Self("robot".to_owned())
        } else {
            Self(slug.to_owned())
        }
    }

    /// This id with a numeric suffix (`name-2`), still at most 63 characters.
    pub fn with_suffix(&self, n: u32) -> Self {
        let suffix = format!("-{n}");
        let keep = MAX_ROBOT_ID_LEN - suffix.len();
        let base = if self.0.len() > keep {
            self.0[..keep].trim_end_matches('-')
        } else {
            &self.0
        };
        Self(format!("{base}{suffix}"))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl TryFrom<String> for RobotId {
    type Error = InvalidRobotId;
    fn try_from(value: String) -> Result<Self, Self::Error> {
        Self::parse(&value)
    }
}

impl From<RobotId> for String {
    fn from(id: RobotId) -> Self {
        id.0
    }
}

impl AsRef<str> for RobotId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

/// A new id `PREFIX_TTTTTTTTTTTT_RRRRRRRRRRRRRRRR`: 48 bits of milliseconds and 64 random bits
/// mixed with a process counter (so two ids made in the same millisecond differ even if the
/// generator repeated).
pub fn new_id(prefix: &str) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let ms = u64::try_from(now_ms()).unwrap_or(0) & 0xffff_ffff_ffff;
    let count = COUNTER.fetch_add(1, Ordering::Relaxed);
    let bits = rand::random::<u64>() ^ count.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    format!("{prefix}_{ms:012x}_{bits:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_slugs() {
        assert!(RobotId::parse("food-robot-6dof").is_ok());
        assert!(RobotId::parse("0abc").is_ok());
        assert!(RobotId::parse(&"a".repeat(63)).is_ok());
        for bad in ["", "-a", "A", "a_b", "a b", "é", &"a".repeat(64)] {
            assert!(RobotId::parse(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn slugs_names() {
        assert_eq!(
            RobotId::from_name("Food Robot (6 DoF)").as_str(),
            "food-robot-6-dof"
        );
        assert_eq!(RobotId::from_name("  ---  ").as_str(), "robot");
        assert_eq!(RobotId::from_name("Ärm").as_str(), "rm");
        let long = RobotId::from_name(&"x".repeat(100));
        assert_eq!(long.as_str().len(), 63);
        assert!(RobotId::parse(long.with_suffix(12).as_str()).is_ok());
        assert_eq!(long.with_suffix(12).as_str().len(), 63);
        assert_eq!(RobotId::from_name("arm").with_suffix(2).as_str(), "arm-2");
    }

    #[test]
    fn generated_ids_differ_and_carry_the_prefix() {
        let a = new_id("plan");
        let b = new_id("plan");
        assert_ne!(a, b);
        assert!(a.starts_with("plan_"));
        assert_eq!(a.len(), "plan_".len() + 12 + 1 + 16);
    }
}
