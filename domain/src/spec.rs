//! The domain specification: views, state variables, actions and experts, read from TOML.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Longest view, camera or expert id, in bytes (ids become Zenoh key chunks).
pub const MAX_ID_BYTES: usize = 64;

const ONION_SORTING_TOML: &str = include_str!("../specs/onion_sorting.toml");
const PATROL_TOML: &str = include_str!("../specs/patrol.toml");

/// Names of the domains shipped with the crate, usable with [`DomainSpec::builtin`].
pub const BUILTIN_DOMAINS: &[&str] = &["onion_sorting", "patrol"];

/// Why a domain specification was refused.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("domain spec is not valid TOML or misses a field: {0}")]
    Parse(#[from] toml::de::Error),
    #[error("cannot read domain spec: {path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("unknown built-in domain {name:?}; known: {known}")]
    UnknownBuiltin { name: String, known: String },
    #[error("{what} must not be empty")]
    Empty { what: String },
    #[error("duplicate {what} {name:?}")]
    Duplicate { what: String, name: String },
    #[error("{what} {id:?} is not a valid id: {reason}")]
    BadId {
        what: String,
        id: String,
        reason: &'static str,
    },
    #[error("{field} must be {requirement}, got {value}")]
    OutOfRange {
        field: &'static str,
        requirement: &'static str,
        value: String,
    },
    #[error("state id needs {expected} class indices (one per state variable), got {got}")]
    StateArity { expected: usize, got: usize },
    #[error(
        "class index {index} of state variable {var:?} is out of range (it has {classes} classes)"
    )]
    ClassIndex {
        var: String,
        index: usize,
        classes: usize,
    },
    #[error("state id {id} is out of range (the domain has {states} states)")]
    StateIdRange { id: usize, states: usize },
}

/// Model input resolution (the camera resolution is separate and set by the source).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    pub height: u32,
    pub width: u32,
}

/// One view; its position in [`DomainSpec::views`] is the model's view index.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSpec {
    pub name: String,
    /// Default camera id (the Zenoh key chunk the camera publishes under).
    pub camera: String,
}

/// One discrete state variable and its classes, in class-index order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateVar {
    pub name: String,
    pub classes: Vec<String>,
}

/// The action classes, in class-index order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    pub classes: Vec<String>,
}

/// The experts whose state and action are recognised; more than one means the masking paradigm.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertsSpec {
    pub names: Vec<String>,
}

/// A validated domain specification; the only place a domain is defined.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DomainSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub frame_rate_hz: f64,
    /// Action window in frames: the action of frame t is recognised from frames t-window+1..=t.
    pub window: usize,
    pub depth_units_per_m: u32,
    pub input: InputSpec,
    pub views: Vec<ViewSpec>,
    /// Order matters: the mixed-radix state id has the first variable varying fastest.
    pub state: Vec<StateVar>,
    pub action: ActionSpec,
    pub experts: ExpertsSpec,
}

impl DomainSpec {
    /// Parses and validates a spec from TOML text.
    pub fn from_toml_str(text: &str) -> Result<Self, SpecError> {
        let spec: DomainSpec = toml::from_str(text)?;
        spec.validate()?;
        Ok(spec)
    }

    /// Reads, parses and validates a spec file.
    pub fn from_path(path: &Path) -> Result<Self, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// One of the specs shipped with this crate (see [`BUILTIN_DOMAINS`]).
    pub fn builtin(name: &str) -> Result<Self, SpecError> {
        let text = match name {
            "onion_sorting" => ONION_SORTING_TOML,
            "patrol" => PATROL_TOML,
            _ => {
                return Err(SpecError::UnknownBuiltin {
                    name: name.to_owned(),
                    known: BUILTIN_DOMAINS.join(", "),
                });
            }
        };
        Self::from_toml_str(text)
    }

    /// A built-in name, or else a path to a spec file.
    pub fn builtin_or_path(name_or_path: &str) -> Result<Self, SpecError> {
        if BUILTIN_DOMAINS.contains(&name_or_path) {
            Self::builtin(name_or_path)
        } else {
            Self::from_path(Path::new(name_or_path))
        }
    }

    /// The spec as TOML (round-trips through [`DomainSpec::from_toml_str`]).
    pub fn to_toml_string(&self) -> String {
        // Serialising plain strings, numbers and tables cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// Checks every invariant the rest of the system relies on.
    pub fn validate(&self) -> Result<(), SpecError> {
        check_id("domain name", &self.name)?;
        if !(self.frame_rate_hz.is_finite() && self.frame_rate_hz > 0.0) {
            return Err(SpecError::OutOfRange {
                field: "frame_rate_hz",
                requirement: "a finite number > 0",
                value: self.frame_rate_hz.to_string(),
            });
        }
        if self.window == 0 {
            return Err(SpecError::OutOfRange {
                field: "window",
                requirement: ">= 1",
                value: "0".into(),
            });
        }
        if self.depth_units_per_m == 0 {
            return Err(SpecError::OutOfRange {
                field: "depth_units_per_m",
                requirement: ">= 1",
                value: "0".into(),
            });
        }
        if self.input.height == 0 || self.input.width == 0 {
            return Err(SpecError::OutOfRange {
                field: "input",
                requirement: "a resolution with height and width >= 1",
                value: format!("{}x{}", self.input.height, self.input.width),
            });
        }
        non_empty("views", self.views.len())?;
        unique("view name", self.views.iter().map(|v| v.name.as_str()))?;
        unique("view camera", self.views.iter().map(|v| v.camera.as_str()))?;
        for v in &self.views {
            check_id("view name", &v.name)?;
            check_id("view camera", &v.camera)?;
        }
        non_empty("state variables", self.state.len())?;
        unique("state variable", self.state.iter().map(|s| s.name.as_str()))?;
        for s in &self.state {
            check_name("state variable name", &s.name)?;
            non_empty(
                &format!("classes of state variable {:?}", s.name),
                s.classes.len(),
            )?;
            for c in &s.classes {
                check_name(&format!("class of state variable {:?}", s.name), c)?;
            }
            unique(
                &format!("class of state variable {:?}", s.name),
                s.classes.iter().map(String::as_str),
            )?;
        }
        non_empty("action classes", self.action.classes.len())?;
        for c in &self.action.classes {
            check_name("action class", c)?;
        }
        unique(
            "action class",
            self.action.classes.iter().map(String::as_str),
        )?;
        non_empty("experts", self.experts.names.len())?;
        for e in &self.experts.names {
            check_id("expert name", e)?;
        }
        unique("expert name", self.experts.names.iter().map(String::as_str))?;
        Ok(())
    }

    /// Number of joint states (product of the class counts).
    pub fn n_states(&self) -> usize {
        self.state.iter().map(|s| s.classes.len()).product()
    }

    /// Number of experts; more than one means the masking paradigm.
    pub fn n_experts(&self) -> usize {
        self.experts.names.len()
    }

    /// Mixed-radix joint state id from class indices in spec order, first variable fastest.
    pub fn state_id(&self, classes: &[usize]) -> Result<usize, SpecError> {
        if classes.len() != self.state.len() {
            return Err(SpecError::StateArity {
                expected: self.state.len(),
                got: classes.len(),
            });
        }
        let mut id = 0usize;
        let mut radix = 1usize;
        for (var, &index) in self.state.iter().zip(classes) {
            if index >= var.classes.len() {
                return Err(SpecError::ClassIndex {
                    var: var.name.clone(),
                    index,
                    classes: var.classes.len(),
                });
            }
            id += index * radix;
            radix *= var.classes.len();
        }
        Ok(id)
    }

    /// Inverse of [`DomainSpec::state_id`].
    pub fn state_classes(&self, id: usize) -> Result<Vec<usize>, SpecError> {
        let states = self.n_states();
        if id >= states {
            return Err(SpecError::StateIdRange { id, states });
        }
        let mut rest = id;
        Ok(self
            .state
            .iter()
            .map(|v| {
                let c = rest % v.classes.len();
                rest /= v.classes.len();
                c
            })
            .collect())
    }

    /// Index of a view by name.
    pub fn view_index(&self, name: &str) -> Option<usize> {
        self.views.iter().position(|v| v.name == name)
    }

    /// Index of a state variable by name.
    pub fn state_index(&self, name: &str) -> Option<usize> {
        self.state.iter().position(|v| v.name == name)
    }

    /// Class index of `class` in state variable `var` (by index).
    pub fn class_index(&self, var: usize, class: &str) -> Option<usize> {
        self.state.get(var)?.classes.iter().position(|c| c == class)
    }

    /// Index of an action class by name.
    pub fn action_index(&self, class: &str) -> Option<usize> {
        self.action.classes.iter().position(|c| c == class)
    }

    /// Index of an expert by name.
    pub fn expert_index(&self, name: &str) -> Option<usize> {
        self.experts.names.iter().position(|c| c == name)
    }

    /// Frame period in nanoseconds (rounded).
    pub fn frame_period_ns(&self) -> u64 {
        (1e9 / self.frame_rate_hz).round() as u64
    }

    /// Stable digest: sha256 (lowercase hex) of the canonical JSON serialisation of the spec,
    /// so formatting and comments of the TOML file do not change it.
    pub fn digest(&self) -> String {
        // Serialising plain strings, numbers and vectors cannot fail.
        let canonical = serde_json::to_vec(self).unwrap_or_default();
        let hash = Sha256::digest(&canonical);
        hash.iter().map(|b| format!("{b:02x}")).collect()
    }
}

fn non_empty(what: &str, len: usize) -> Result<(), SpecError> {
    if len == 0 {
        return Err(SpecError::Empty { what: what.into() });
    }
    Ok(())
}

fn unique<'a>(what: &str, names: impl Iterator<Item = &'a str>) -> Result<(), SpecError> {
    let mut seen = HashSet::new();
    for n in names {
        if !seen.insert(n) {
            return Err(SpecError::Duplicate {
                what: what.into(),
                name: n.into(),
            });
        }
    }
    Ok(())
}

/// Names of variables and classes: non-empty, no whitespace or control characters.
fn check_name(what: &str, name: &str) -> Result<(), SpecError> {
    if name.is_empty() {
        return Err(SpecError::Empty { what: what.into() });
    }
    if name.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(SpecError::BadId {
            what: what.into(),
            id: name.into(),
            reason: "contains whitespace or control characters",
        });
    }
    Ok(())
}

/// Checks an id that becomes a Zenoh key chunk or a file name.
pub fn check_id(what: &str, id: &str) -> Result<(), SpecError> {
    check_name(what, id)?;
    if id.len() > MAX_ID_BYTES {
        return Err(SpecError::BadId {
            what: what.into(),
            id: id.into(),
            reason: "longer than 64 bytes",
        });
    }
    if id
        .chars()
        .any(|c| matches!(c, '/' | '*' | '$' | '?' | '#' | '\\'))
    {
        return Err(SpecError::BadId {
            what: what.into(),
            id: id.into(),
            reason: "contains one of the key metacharacters / * $ ? # \\",
        });
    }
    if id == "." || id == ".." {
        return Err(SpecError::BadId {
            what: what.into(),
            id: id.into(),
            reason: "is a relative path component",
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_parse_and_validate() {
        for name in BUILTIN_DOMAINS {
            let spec = DomainSpec::builtin(name).unwrap();
            assert_eq!(spec.name, *name);
            assert_eq!(spec.window, 5);
            assert_eq!(spec.frame_rate_hz, 10.0);
            assert_eq!(spec.frame_period_ns(), 100_000_000);
        }
        let onion = DomainSpec::builtin("onion_sorting").unwrap();
        assert_eq!(onion.views.len(), 3);
        assert_eq!(onion.n_states(), 48);
        assert_eq!(onion.n_experts(), 1);
        let patrol = DomainSpec::builtin("patrol").unwrap();
        assert_eq!(patrol.views.len(), 2);
        assert_eq!(patrol.n_experts(), 2);
        assert_eq!(patrol.n_states(), 12 * 8 * 4);
    }

    #[test]
    fn onion_state_id_is_the_published_convention() {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        for status in 0..3 {
            for eef in 0..4 {
                for onion in 0..4 {
                    let sid = spec.state_id(&[onion, eef, status]).unwrap();
                    assert_eq!(sid, onion + 4 * (eef + 4 * status));
                    assert_eq!(spec.state_classes(sid).unwrap(), vec![onion, eef, status]);
                }
            }
        }
        assert!(matches!(
            spec.state_id(&[0, 0]),
            Err(SpecError::StateArity {
                expected: 3,
                got: 2
            })
        ));
        assert!(matches!(
            spec.state_id(&[4, 0, 0]),
            Err(SpecError::ClassIndex { index: 4, .. })
        ));
        assert!(matches!(
            spec.state_classes(48),
            Err(SpecError::StateIdRange { id: 48, states: 48 })
        ));
    }

    #[test]
    fn digest_ignores_formatting_but_not_content() {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let d = spec.digest();
        assert_eq!(d.len(), 64);
        assert!(d.chars().all(|c| c.is_ascii_hexdigit()));
        let reparsed = DomainSpec::from_toml_str(&spec.to_toml_string()).unwrap();
        assert_eq!(reparsed, spec);
        assert_eq!(reparsed.digest(), d);
        let mut other = spec.clone();
        other.window = 4;
        assert_ne!(other.digest(), d);
        assert_ne!(DomainSpec::builtin("patrol").unwrap().digest(), d);
    }

    #[test]
    fn unknown_builtin_names_the_known_ones() {
        let err = DomainSpec::builtin("juggling").unwrap_err();
        assert!(err.to_string().contains("onion_sorting, patrol"), "{err}");
    }

    fn edit(f: impl FnOnce(&mut DomainSpec)) -> SpecError {
        let mut spec = DomainSpec::builtin("onion_sorting").unwrap();
        f(&mut spec);
        spec.validate().unwrap_err()
    }

    #[test]
    fn validation_errors_are_typed_and_say_what() {
        let e = edit(|s| s.window = 0);
        assert!(matches!(
            e,
            SpecError::OutOfRange {
                field: "window",
                ..
            }
        ));
        let e = edit(|s| s.frame_rate_hz = 0.0);
        assert!(matches!(
            e,
            SpecError::OutOfRange {
                field: "frame_rate_hz",
                ..
            }
        ));
        let e = edit(|s| s.frame_rate_hz = f64::NAN);
        assert!(matches!(
            e,
            SpecError::OutOfRange {
                field: "frame_rate_hz",
                ..
            }
        ));
        let e = edit(|s| s.input.width = 0);
        assert!(matches!(e, SpecError::OutOfRange { field: "input", .. }));
        let e = edit(|s| s.depth_units_per_m = 0);
        assert!(matches!(e, SpecError::OutOfRange { .. }));
        let e = edit(|s| s.views[1].name = "front".into());
        assert!(
            matches!(e, SpecError::Duplicate { ref name, .. } if name == "front"),
            "{e}"
        );
        let e = edit(|s| s.views[1].camera = "cam/1".into());
        assert!(matches!(e, SpecError::BadId { .. }), "{e}");
        for bad in ["a*b", "a$b", "a?b", "a#b", "a b", "a\tb", ""] {
            let e = edit(|s| s.views[0].camera = bad.into());
            assert!(
                matches!(e, SpecError::BadId { .. } | SpecError::Empty { .. }),
                "{bad}: {e}"
            );
        }
        let e = edit(|s| s.experts.names[0] = "x".repeat(65));
        assert!(e.to_string().contains("64 bytes"), "{e}");
        let e = edit(|s| s.state[0].classes.clear());
        assert!(matches!(e, SpecError::Empty { .. }), "{e}");
        let e = edit(|s| s.state[2].classes[1] = "blemished".into());
        assert!(matches!(e, SpecError::Duplicate { .. }), "{e}");
        let e = edit(|s| s.state[1].name = "onion_loc".into());
        assert!(matches!(e, SpecError::Duplicate { .. }), "{e}");
        let e = edit(|s| s.action.classes.clear());
        assert!(matches!(e, SpecError::Empty { .. }), "{e}");
        let e = edit(|s| s.action.classes[0] = "inspect".into());
        assert!(matches!(e, SpecError::Duplicate { .. }), "{e}");
        let e = edit(|s| s.experts.names.clear());
        assert!(matches!(e, SpecError::Empty { .. }), "{e}");
        let e = edit(|s| s.views.clear());
        assert!(matches!(e, SpecError::Empty { .. }), "{e}");
        let e = edit(|s| s.name = String::new());
        assert!(matches!(e, SpecError::Empty { .. }), "{e}");
    }

    #[test]
    fn parse_errors_are_reported_not_panicked() {
        assert!(matches!(
            DomainSpec::from_toml_str("name = 3"),
            Err(SpecError::Parse(_))
        ));
        let text = format!("{ONION_SORTING_TOML}\nsurprise = 1\n");
        assert!(matches!(
            DomainSpec::from_toml_str(&text),
            Err(SpecError::Parse(_))
        ));
        let err = DomainSpec::from_path(Path::new("/nonexistent/spec.toml")).unwrap_err();
        assert!(err.to_string().ends_with("/nonexistent/spec.toml"), "{err}");
    }

    #[test]
    fn lookups() {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        assert_eq!(spec.view_index("top"), Some(2));
        assert_eq!(spec.state_index("status"), Some(2));
        assert_eq!(spec.class_index(2, "unknown"), Some(2));
        assert_eq!(spec.action_index("place_in_bin"), Some(2));
        assert_eq!(spec.expert_index("sorter"), Some(0));
        assert_eq!(spec.view_index("back"), None);
    }
}
