//! Paths to fields of an input document, for error messages.
//!
//! Every validation error of the core names the offending field, e.g. `joints[3].q_max`. The
//! HTTP layer turns the same path into an RFC 6901 JSON pointer (`/joints/3/q_max`) for the
//! problem-details body, so both renderings live here. [`bounded`] and [`display_bounded`] keep
//! an error message that quotes its input (an unknown member's name, a path) to a bounded size.

use std::fmt;

/// One step of a [`FieldPath`]: an object key or an array index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Segment {
    Key(String),
    Index(usize),
}

/// A path from the root of a document to one of its fields.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FieldPath(Vec<Segment>);

impl FieldPath {
    /// The document root.
    pub fn root() -> Self {
        Self(Vec::new())
    }

    /// A path of a single key.
    pub fn key(name: &str) -> Self {
        Self(vec![Segment::Key(name.to_owned())])
    }

    /// This path extended by an object key.
    pub fn at(&self, name: &str) -> Self {
        let mut next = self.clone();
        next.0.push(Segment::Key(name.to_owned()));
        next
    }

    /// This path extended by an array index.
    pub fn index(&self, i: usize) -> Self {
        let mut next = self.clone();
        next.0.push(Segment::Index(i));
        next
    }

    /// The segments, root first.
    pub fn segments(&self) -> &[Segment] {
        &self.0
    }

    /// The path as an RFC 6901 JSON pointer (`""` for the root).
    pub fn json_pointer(&self) -> String {
        let mut out = String::new();
        for segment in &self.0 {
            out.push('/');
            match segment {
                Segment::Key(k) => out.push_str(&k.replace('~', "~0").replace('/', "~1")),
                Segment::Index(i) => out.push_str(&i.to_string()),
            }
        }
        out
    }

    /// Parses the dotted rendering that `serde_path_to_error` produces (`joints[3].q_max`).
    pub fn parse_dotted(text: &str) -> Self {
        let mut segments = Vec::new();
        if text == "." || text.is_empty() {
            return Self(segments);
        }
        for part in text.split('.') {
            let mut rest = part;
            if let Some(open) = rest.find('[') {
                let (key, indices) = rest.split_at(open);
                if !key.is_empty() {
                    segments.push(Segment::Key(key.to_owned()));
                }
                rest = indices;
                while let Some(stripped) = rest.strip_prefix('[') {
                    let close = stripped.find(']').unwrap_or(stripped.len());
                    let inner = &stripped[..close];
                    match inner.parse::<usize>() {
                        Ok(i) => segments.push(Segment::Index(i)),
                        Err(_) => segments.push(Segment::Key(inner.to_owned())),
                    }
                    rest = stripped.get(close + 1..).unwrap_or("");
                }
            } else if !rest.is_empty() && rest != "?" {
                segments.push(Segment::Key(rest.to_owned()));
            }
        }
        Self(segments)
    }
}

impl fmt::Display for FieldPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return f.write_str("(document)");
        }
        for (n, segment) in self.0.iter().enumerate() {
            match segment {
                Segment::Key(k) if n == 0 => f.write_str(k)?,
                Segment::Key(k) => write!(f, ".{k}")?,
                Segment::Index(i) => write!(f, "[{i}]")?,
            }
        }
        Ok(())
    }
}

/// `text` cut to at most `max` bytes (on a character boundary) with a note of how much was
/// left out, so that no error message repeats its input without a bound.
pub fn bounded(text: String, max: usize) -> String {
    if text.len() <= max {
        return text;
    }
    display_bounded(&text, max)
}

/// `value` displayed in at most `max` bytes as [`bounded`] cuts it, without ever holding the
/// whole text: for errors that quote a large input (serde's unknown-member messages, paths).
pub fn display_bounded(value: &dyn std::fmt::Display, max: usize) -> String {
    use std::fmt::Write;
    /// Keeps the first `keep` bytes written (whole characters) and counts the rest.
    struct Head {
        text: String,
        keep: usize,
        dropped: usize,
    }
    impl Write for Head {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            let room = self.keep.saturating_sub(self.text.len());
            let mut take = room.min(s.len());
            while !s.is_char_boundary(take) {
                take -= 1;
            }
            self.text.push_str(&s[..take]);
            self.dropped += s.len() - take;
            if take < s.len() {
                // Nothing after a cut is kept, so the kept head stays a prefix.
                self.keep = self.text.len();
            }
            Ok(())
        }
    }
    let mut head = Head {
        text: String::new(),
        keep: max,
        dropped: 0,
    };
    let _ = write!(head, "{value}");
    if head.dropped == 0 {
        return head.text;
    }
    // Room for the note: cut the head back to leave 40 bytes.
    let mut cut = max.saturating_sub(40).min(head.text.len());
    while !head.text.is_char_boundary(cut) {
        cut -= 1;
    }
    let more = head.dropped + head.text.len() - cut;
    head.text.truncate(cut);
    format!("{}... ({more} more bytes)", head.text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_dotted_and_pointer() {
        let p = FieldPath::key("joints").index(3).at("q_max");
        assert_eq!(p.to_string(), "joints[3].q_max");
        assert_eq!(p.json_pointer(), "/joints/3/q_max");
        assert_eq!(FieldPath::root().json_pointer(), "");
        assert_eq!(FieldPath::key("a/b~c").json_pointer(), "/a~1b~0c");
    }

    #[test]
    fn parses_serde_path_to_error_rendering() {
        let p = FieldPath::parse_dotted("known_dynamics.links[2].inertia[5]");
        assert_eq!(p.to_string(), "known_dynamics.links[2].inertia[5]");
        assert_eq!(FieldPath::parse_dotted("."), FieldPath::root());
        assert_eq!(
            FieldPath::parse_dotted("joints[0]").json_pointer(),
            "/joints/0"
        );
    }
}
