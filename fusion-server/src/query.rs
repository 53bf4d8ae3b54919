//! `mvsa/trajectory` selector parameters and reply bodies.
//!
//! Parameters (zenoh separates them with `;`; `&` is accepted too): `since`, `until` (ns since
//! the Unix epoch or RFC 3339), `from_seq` (the first seq wanted: the way to page, or to go on
//! from the live stream), `limit` (1..=[`MAX_LIMIT`], default [`DEFAULT_LIMIT`]),
//! `format` (`json`, `mdp`, `bincode`). Parameters starting with `_` are zenoh's own and are
//! ignored. Anything else is an error whose message lists the valid parameters.

use mvsa_domain::DomainSpec;
use mvsa_proto::{Step, TrajectoryPage};
use serde::Serialize;

use crate::store::Range;

pub const DEFAULT_LIMIT: usize = 1000;
pub const MAX_LIMIT: usize = 10_000;

/// The valid parameters and what they take, for error replies.
pub const VALID: &[(&str, &str)] = &[
    (
        "since",
        "oldest step time: ns since the Unix epoch or RFC 3339 (default: the beginning)",
    ),
    (
        "until",
        "newest step time: ns since the Unix epoch or RFC 3339 (default: now)",
    ),
    (
        "from_seq",
        "first step seq wanted (default 0); to page on, the last seq + 1",
    ),
    ("limit", "most steps per reply, 1..=10000 (default 1000)"),
    (
        "format",
        "json (default), mdp (state_id, action_id rows) or bincode",
    ),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Json,
    Mdp,
    Bincode,
}

/// A parsed trajectory query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrajectoryQuery {
    pub range: Range,
    pub format: Format,
}

/// A refused query: the message and the valid parameters.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct QueryError {
    pub message: String,
    /// Metrics label.
    pub cause: &'static str,
}

impl QueryError {
    fn new(cause: &'static str, message: String) -> Self {
        Self { message, cause }
    }

    /// The error reply body: one JSON document.
    pub fn to_json(&self) -> Vec<u8> {
        #[derive(Serialize)]
        struct Body<'a> {
            error: &'a str,
            valid_parameters: serde_json::Map<String, serde_json::Value>,
        }
        let valid = VALID
            .iter()
            .map(|(k, v)| ((*k).to_owned(), serde_json::Value::String((*v).to_owned())))
            .collect();
        serde_json::to_vec(&Body {
            error: &self.message,
            valid_parameters: valid,
        })
        .unwrap_or_default()
    }
}

fn parse_time(name: &str, value: &str) -> Result<u64, QueryError> {
    if let Ok(ns) = value.parse::<u64>() {
        return Ok(ns);
    }
    let t = humantime::parse_rfc3339_weak(value).map_err(|e| {
        QueryError::new(
            "bad_value",
            format!(
                "{name}={value:?} is neither ns since the Unix epoch nor an RFC 3339 time ({e})"
            ),
        )
    })?;
    t.duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos().min(u128::from(u64::MAX)) as u64)
        .map_err(|_| QueryError::new("bad_value", format!("{name}={value:?} is before 1970")))
}

/// Parses a selector's parameter string.
pub fn parse(parameters: &str) -> Result<TrajectoryQuery, QueryError> {
    let mut q = TrajectoryQuery {
        range: Range::all(DEFAULT_LIMIT),
        format: Format::Json,
    };
    let mut seen: Vec<&str> = Vec::new();
    for part in parameters.split([';', '&']).filter(|p| !p.is_empty()) {
        let (name, value) = part.split_once('=').unwrap_or((part, ""));
        if name.starts_with('_') {
            continue;
        }
        if seen.contains(&name) {
            return Err(QueryError::new(
                "duplicate_parameter",
                format!("parameter {name:?} given twice"),
            ));
        }
        seen.push(name);
        match name {
            "since" => q.range.since_ns = parse_time(name, value)?,
            "until" => q.range.until_ns = parse_time(name, value)?,
            "from_seq" => {
                q.range.from_seq = value.parse::<u64>().map_err(|_| {
                    QueryError::new(
                        "bad_value",
                        format!("from_seq={value:?}: a step seq, a whole number from 0"),
                    )
                })?;
            }
            "limit" => {
                q.range.limit = value
                    .parse::<usize>()
                    .ok()
                    .filter(|l| (1..=MAX_LIMIT).contains(l))
                    .ok_or_else(|| {
                        QueryError::new(
                            "bad_value",
                            format!("limit={value:?}: a whole number from 1 to {MAX_LIMIT}"),
                        )
                    })?;
            }
            "format" => {
                q.format = match value {
                    "json" => Format::Json,
                    "mdp" => Format::Mdp,
                    "bincode" => Format::Bincode,
                    other => {
                        return Err(QueryError::new(
                            "bad_value",
                            format!("format={other:?}: one of json, mdp, bincode"),
                        ));
                    }
                }
            }
            other => {
                return Err(QueryError::new(
                    "unknown_parameter",
                    format!(
                        "unknown parameter {other:?}; valid: {}",
                        VALID.iter().map(|(k, _)| *k).collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
    }
    if q.range.since_ns > q.range.until_ns {
        return Err(QueryError::new(
            "bad_value",
            format!(
                "since ({}) is after until ({})",
                q.range.since_ns, q.range.until_ns
            ),
        ));
    }
    Ok(q)
}

/// The `format=mdp` body: the rows an IRL learner consumes.
#[derive(Debug, Serialize, PartialEq)]
pub struct MdpPage {
    pub domain: String,
    pub expert: Option<String>,
    /// State variables and their classes: `state_id` is mixed radix over them, the first
    /// variable fastest (onion sorting: `onion_loc + 4 (eef_loc + 4 status)`).
    pub state_variables: Vec<MdpVariable>,
    pub state_count: usize,
    pub actions: Vec<String>,
    pub columns: [&'static str; 5],
    /// `[seq, time_ns, expert index, state_id, action_id]`; ids are null where a variable
    /// or the action is unknown.
    pub rows: Vec<MdpRow>,
    pub truncated: bool,
}

/// `[seq, time_ns, expert index, state_id, action_id]`.
pub type MdpRow = (u64, u64, usize, Option<usize>, Option<u32>);

#[derive(Debug, Serialize, PartialEq)]
pub struct MdpVariable {
    pub name: String,
    pub classes: Vec<String>,
}

/// Renders a page in the asked format: `(body, encoding)`.
pub fn render(
    spec: &DomainSpec,
    page: &TrajectoryPage,
    format: Format,
) -> Result<(Vec<u8>, &'static str), String> {
    match format {
        Format::Json => serde_json::to_vec(page)
            .map(|b| (b, "application/json"))
            .map_err(|e| e.to_string()),
        Format::Bincode => bincode::serde::encode_to_vec(page, bincode::config::standard())
            .map(|b| (b, mvsa_proto::TRAJECTORY_PAGE_BINCODE_ENCODING))
            .map_err(|e| e.to_string()),
        Format::Mdp => {
            let rows = page
                .steps
                .iter()
                .map(|s| {
                    let expert = spec.expert_index(s.expert.as_str()).unwrap_or(0);
                    (s.seq, s.time_ns, expert, state_id(spec, s), s.action.index)
                })
                .collect();
            let body = MdpPage {
                domain: page.domain.clone(),
                expert: page.expert.as_ref().map(|e| e.as_str().to_owned()),
                state_variables: spec
                    .state
                    .iter()
                    .map(|v| MdpVariable {
                        name: v.name.clone(),
                        classes: v.classes.clone(),
                    })
                    .collect(),
                state_count: spec.n_states(),
                actions: spec.action.classes.clone(),
                columns: ["seq", "time_ns", "expert", "state_id", "action_id"],
                rows,
                truncated: page.truncated,
            };
            serde_json::to_vec(&body)
                .map(|b| (b, "application/json"))
                .map_err(|e| e.to_string())
        }
    }
}

/// The step's mixed-radix state id, `None` if a variable is unknown.
pub fn state_id(spec: &DomainSpec, step: &Step) -> Option<usize> {
    let classes: Option<Vec<usize>> = step
        .states
        .iter()
        .map(|p| p.index.map(|i| i as usize))
        .collect();
    spec.state_id(&classes?).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_each_parameter() {
        let q = parse("").unwrap();
        assert_eq!(q.range.limit, DEFAULT_LIMIT);
        assert_eq!((q.range.since_ns, q.range.until_ns), (0, u64::MAX));
        assert_eq!(q.format, Format::Json);
        let q = parse("since=5;until=9&limit=3;format=mdp;_anyke").unwrap();
        assert_eq!(
            (q.range.since_ns, q.range.until_ns, q.range.limit),
            (5, 9, 3)
        );
        assert_eq!(q.format, Format::Mdp);
        let q = parse("since=2026-12-12T20:00:00Z;format=bincode").unwrap();
        assert_eq!(q.range.since_ns, 1_797_105_600_000_000_000);
        assert_eq!(q.format, Format::Bincode);
        assert_eq!(q.range.from_seq, 0);
        assert_eq!(
            parse("from_seq=42;limit=7").unwrap().range,
            Range {
                since_ns: 0,
                until_ns: u64::MAX,
                from_seq: 42,
                limit: 7,
            }
        );
    }

    #[test]
    fn bad_parameters_name_the_valid_ones() {
        for (params, cause, says) in [
            (
                "sinse=4",
                "unknown_parameter",
                "valid: since, until, from_seq, limit, format",
            ),
            ("from_seq=-1", "bad_value", "a step seq"),
            ("from_seq=x", "bad_value", "a step seq"),
            ("limit=0", "bad_value", "1 to 10000"),
            ("limit=abc", "bad_value", "1 to 10000"),
            ("limit=10001", "bad_value", "1 to 10000"),
            ("format=xml", "bad_value", "json, mdp, bincode"),
            ("since=yesterday", "bad_value", "RFC 3339"),
            ("since=9;until=3", "bad_value", "after until"),
            ("limit=1;limit=2", "duplicate_parameter", "twice"),
        ] {
            let err = parse(params).unwrap_err();
            assert_eq!(err.cause, cause, "{params}");
            assert!(err.message.contains(says), "{params}: {}", err.message);
            let body: serde_json::Value = serde_json::from_slice(&err.to_json()).unwrap();
            assert!(body["valid_parameters"]["format"].is_string(), "{params}");
        }
    }

    /// One parameter as a client might write it, well or badly.
    fn parameter() -> impl proptest::strategy::Strategy<Value = String> {
        use proptest::prelude::*;
        let name = prop_oneof![
            Just("since".to_owned()),
            Just("until".to_owned()),
            Just("limit".to_owned()),
            Just("format".to_owned()),
            Just("from_seq".to_owned()),
            Just("_x".to_owned()),
            "[a-z_]{0,6}",
        ];
        let value = prop_oneof![
            any::<u64>().prop_map(|n| n.to_string()),
            (0u64..20_000).prop_map(|n| n.to_string()),
            Just("json".to_owned()),
            Just("mdp".to_owned()),
            "[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\\.[0-9]{1,9})?Z?",
            "\\PC{0,12}",
        ];
        (name, proptest::option::of(value)).prop_map(|(n, v)| match v {
            Some(v) => format!("{n}={v}"),
            None => n,
        })
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 4000, ..Default::default() })]
        /// Any parameter string is a query within the bounds or a refusal the client can read.
        #[test]
        fn any_parameters_give_a_bounded_query_or_a_named_refusal(
            parts in proptest::collection::vec(parameter(), 0..5),
            glue in "[;&]",
            noise in "\\PC{0,40}",
        ) {
            for text in [parts.join(&glue), noise] {
                match parse(&text) {
                    Ok(q) => {
                        proptest::prop_assert!(q.range.since_ns <= q.range.until_ns, "{text}");
                        proptest::prop_assert!((1..=MAX_LIMIT).contains(&q.range.limit), "{text}");
                    }
                    Err(e) => {
                        proptest::prop_assert!(
                            ["unknown_parameter", "bad_value", "duplicate_parameter"]
                                .contains(&e.cause),
                            "{text}: {}",
                            e.cause
                        );
                        let body: serde_json::Value = serde_json::from_slice(&e.to_json()).unwrap();
                        proptest::prop_assert_eq!(body["error"].as_str(), Some(e.message.as_str()));
                    }
                }
            }
        }
    }

    #[test]
    fn onion_state_id_follows_the_published_convention() {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let step = |onion: u32, eef: u32, status: u32| Step {
            expert: mvsa_proto::ExpertId::new("sorter").unwrap(),
            seq: 0,
            time_ns: 0,
            span_ns: 0,
            states: [("onion_loc", onion), ("eef_loc", eef), ("status", status)]
                .iter()
                .map(|(n, i)| mvsa_proto::Prediction {
                    name: (*n).into(),
                    label: String::new(),
                    index: Some(*i),
                    prob: 1.0,
                })
                .collect(),
            action: mvsa_proto::Prediction {
                name: "action".into(),
                label: "claim".into(),
                index: Some(0),
                prob: 1.0,
            },
            views: vec![],
            model_id: String::new(),
        };
        for (o, e, s) in [(0, 0, 0), (3, 2, 1), (1, 3, 2)] {
            assert_eq!(
                state_id(&spec, &step(o, e, s)),
                Some((o + 4 * (e + 4 * s)) as usize)
            );
        }
        let mut unknown = step(0, 0, 0);
        unknown.states[1].index = None;
        assert_eq!(state_id(&spec, &unknown), None);
    }
}
