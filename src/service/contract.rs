//! The finishing touches of the OpenAPI document that no single handler can add, applied once
//! the routes are merged ([`finish`]).
//!
//! - **Security**: API keys are optional (a server without `--api-key` is open), so the
//!   document's default requirement is "none, or the bearer key" (`[{}, {"api_key": []}]`),
//!   which the `/v1` operations inherit; health, readiness and metrics never need a key and say
//!   `security: []`. Generated clients then let every call go with or without a token.
//! - **Request ids**: every operation takes an optional `x-request-id` header and every
//!   response carries one (the client's, if it is 1 to [`MAX_REQUEST_ID_LEN`] printable ASCII
//!   characters, otherwise a generated one).
//! - **The server's own answers**: a request head the HTTP server cannot take is answered
//!   before any route sees it, 414 (a URI over 65 534 bytes) or 431 (too many or too large
//!   headers), as problem details without `x-request-id` (`super::server`); every operation,
//!   health, readiness and metrics included, lists both.
//! - `servers` and `info.contact`.
//! - **Limits**: the bounds the service enforces (ranges, lengths, item counts, the robot-id
//!   pattern) are declared on the schemas and parameters from the same constants the
//!   validation uses ([`LIMITS`], [`PARAMETER_LIMITS`]): schema attributes take only literals,
//!   so the numbers live in the core and the service, and nowhere else.
//! - **Closed extensions**: a plan or cycle body is the planner's document plus the service's
//!   `dynamics` and `model_version` (a flattened field, which utoipa renders as `allOf` of the
//!   document and the extra members). The document rejects unknown members
//!   (`additionalProperties: false`), so under `allOf` it would reject the service's two as
//!   well; the bodies of [`CLOSED_EXTENSIONS`] are therefore written as one object with every
//!   member, closed, and the document's own schema is dropped when nothing else refers to it.
//! - **Output samples**: the bound on the samples a plan or cycle document holds
//!   ([`MAX_SAMPLES`]) is not a bound of one field (it is a move time over a period), so the
//!   period fields say it in their descriptions, from the constant.
//! - **Unsigned integers** (seeds, counts: `u64` and `usize` in the types) are declared
//!   `format: uint64` with a maximum of 2^64 - 1 unless a lower one is set: the service
//!   takes values up to that, beyond what `int64` says, and refuses larger ones.

use utoipa::Number;
use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::info::ContactBuilder;
use utoipa::openapi::path::{Operation, ParameterBuilder, ParameterIn, PathItem};
use utoipa::openapi::schema::{ArrayItems, KnownFormat, SchemaFormat, SchemaType};
use utoipa::openapi::security::SecurityRequirement;
use utoipa::openapi::server::ServerBuilder;
use utoipa::openapi::{ObjectBuilder, OpenApi, RefOr, Required, Schema, Type};

use super::MAX_REQUEST_ID_LEN;
use crate::identify::{
    MAX_TIME_BUDGET_S, MAX_TRAIN_ITERATIONS, MAX_TRAIN_POPULATION, MIN_TRAIN_POPULATION,
};
use crate::planner::{
    MAX_CONTROL_PERIOD, MAX_DURATION_S, MAX_ITERATIONS, MAX_MU, MAX_POPULATION,
    MAX_REFINE_ITERATIONS, MAX_SAMPLES, MIN_CONTROL_PERIOD, MIN_MU, MIN_POPULATION,
};
use crate::robot::{MAX_DESCRIPTION_CHARS, MAX_JOINT_NAME_CHARS, MAX_LENGTH_M, MAX_NAME_CHARS};
use crate::store::ids::ROBOT_ID_PATTERN;
use crate::trajectory::{MAX_DEGREE, MIN_DEGREE};

/// One bound of a schema.
#[derive(Debug, Clone, Copy)]
pub enum Bound {
    Min(f64),
    /// Greater than.
    Above(f64),
    Max(f64),
    MinInt(usize),
    MaxInt(usize),
    MinItems(usize),
    MaxItems(usize),
    MinLength(usize),
    MaxLength(usize),
    Pattern(&'static str),
    /// A period whose output samples (the longest move time or the takt over the period) are
    /// at most this many: said in the description.
    MaxSamples(usize),
}

use Bound::{
    Above, Max, MaxInt, MaxItems, MaxLength, MaxSamples, Min, MinInt, MinItems, MinLength, Pattern,
};

/// Request bodies that extend a closed planner document with the service's members, written
/// as one closed object (see the module documentation).
pub const CLOSED_EXTENSIONS: &[&str] = &["PlanBody", "CycleBody"];

/// Bounds of component schemas: the schema's name, the path to the property (`items` for an
/// array's items), the bounds.
pub const LIMITS: &[(&str, &[&str], &[Bound])] = &[
    (
        "PlanBody",
        &["duration_s"],
        &[Above(0.0), Max(MAX_DURATION_S)],
    ),
    (
        "PlanBody",
        &["duration_range_s", "items"],
        &[Above(0.0), Max(MAX_DURATION_S)],
    ),
    ("PlanBody", &["regeneration"], &[Min(0.0), Max(1.0)]),
    (
        "PlanBody",
        &["polynomial_degree"],
        &[MinInt(MIN_DEGREE), MaxInt(MAX_DEGREE)],
    ),
    (
        "PlanBody",
        &["control_period_s"],
        &[
            Min(MIN_CONTROL_PERIOD),
            Max(MAX_CONTROL_PERIOD),
            MaxSamples(MAX_SAMPLES),
        ],
    ),
    (
        "CycleBody",
        &["sample_period_s"],
        &[Above(0.0), MaxSamples(MAX_SAMPLES)],
    ),
    (
        "CycleBody",
        &["control_period_s"],
        &[
            Min(MIN_CONTROL_PERIOD),
            Max(MAX_CONTROL_PERIOD),
            MaxSamples(MAX_SAMPLES),
        ],
    ),
    (
        "PlanBody",
        &["sample_period_s"],
        &[Above(0.0), MaxSamples(MAX_SAMPLES)],
    ),
    ("PlanBody", &["time_weight"], &[Min(0.0)]),
    (
        "OptimizerSpec",
        &["population"],
        &[MinInt(MIN_POPULATION), MaxInt(MAX_POPULATION)],
    ),
    (
        "OptimizerSpec",
        &["iterations"],
        &[MinInt(1), MaxInt(MAX_ITERATIONS)],
    ),
    (
        "OptimizerSpec",
        &["refine_iterations"],
        &[MinInt(0), MaxInt(MAX_REFINE_ITERATIONS)],
    ),
    ("OptimizerSpec", &["mu"], &[Min(MIN_MU), Max(MAX_MU)]),
    (
        "BatchBody",
        &["tasks"],
        &[MinItems(1), MaxItems(super::plans::MAX_BATCH)],
    ),
    (
        "PredictBody",
        &["states"],
        &[MaxItems(super::predict::MAX_STATES)],
    ),
    (
        "FkBody",
        &["q"],
        &[MaxItems(super::kinematics::MAX_CONFIGURATIONS)],
    ),
    (
        "SimulateBody",
        &["samples"],
        &[
            MinInt(crate::dataset::MIN_SAMPLES),
            MaxInt(super::simulate::MAX_SIMULATED_SAMPLES),
        ],
    ),
    (
        "RobotSpec",
        &["name"],
        &[MinLength(1), MaxLength(MAX_NAME_CHARS)],
    ),
    (
        "RobotSpec",
        &["description"],
        &[MaxLength(MAX_DESCRIPTION_CHARS)],
    ),
    (
        "JointSpec",
        &["name"],
        &[MinLength(1), MaxLength(MAX_JOINT_NAME_CHARS)],
    ),
    (
        "JointSpec",
        &["d_m"],
        &[Min(-MAX_LENGTH_M), Max(MAX_LENGTH_M)],
    ),
    (
        "JointSpec",
        &["a"],
        &[Min(-MAX_LENGTH_M), Max(MAX_LENGTH_M)],
    ),
    ("RobotBody", &["id"], &[Pattern(ROBOT_ID_PATTERN)]),
    (
        "TrainBody",
        &["population"],
        &[MinInt(MIN_TRAIN_POPULATION), MaxInt(MAX_TRAIN_POPULATION)],
    ),
    (
        "TrainBody",
        &["iterations"],
        &[MinInt(1), MaxInt(MAX_TRAIN_ITERATIONS)],
    ),
    ("TrainBody", &["mu"], &[Min(MIN_MU), Max(MAX_MU)]),
    (
        "TrainBody",
        &["time_budget_s"],
        &[Min(0.0), Max(MAX_TIME_BUDGET_S)],
    ),
];

/// Which parameters a [`PARAMETER_LIMITS`] entry bounds.
#[derive(Debug, Clone, Copy)]
pub enum Where {
    /// The named parameter of every operation whose path starts with the prefix.
    Under(&'static str),
    /// The named parameter of the operations of exactly this path.
    At(&'static str),
}

/// Bounds of operation parameters: where, the parameter's name, the bounds.
pub const PARAMETER_LIMITS: &[(Where, &str, &[Bound])] = &[
    (
        Where::Under("/v1/robots/{id}"),
        "id",
        &[Pattern(ROBOT_ID_PATTERN)],
    ),
    (
        Where::At("/v1/jobs"),
        "robot_id",
        &[Pattern(ROBOT_ID_PATTERN)],
    ),
    (
        Where::At("/v1/jobs"),
        "limit",
        &[MinInt(1), MaxInt(crate::store::MAX_LIST as usize)],
    ),
    (
        Where::At("/v1/robots/{id}/plans"),
        "limit",
        &[MinInt(1), MaxInt(super::plans::MAX_LIST_LIMIT as usize)],
    ),
    (
        Where::At("/v1/robots/{id}/cycles"),
        "limit",
        &[MinInt(1), MaxInt(super::plans::MAX_LIST_LIMIT as usize)],
    ),
    (
        Where::At("/v1/robots/{id}/datasets"),
        "population",
        &[MinInt(MIN_TRAIN_POPULATION), MaxInt(MAX_TRAIN_POPULATION)],
    ),
    (
        Where::At("/v1/robots/{id}/datasets"),
        "iterations",
        &[MinInt(1), MaxInt(MAX_TRAIN_ITERATIONS)],
    ),
    (
        Where::At("/v1/robots/{id}/datasets"),
        "time_budget_s",
        &[Min(0.0), Max(MAX_TIME_BUDGET_S)],
    ),
    (
        Where::Under("/v1/robots/{id}/models/{version}"),
        "version",
        &[MinInt(1)],
    ),
];

/// The request-id header's name.
pub const REQUEST_ID: &str = "x-request-id";

/// Applies the document-wide settings of the module documentation; returns the limits whose
/// schema or parameter is not in the document (a test keeps this empty).
pub fn finish(api: &mut OpenApi) -> Vec<String> {
    let mut missing = Vec::new();
    for name in CLOSED_EXTENSIONS {
        if !close_extension(api, name) {
            missing.push(format!("{name} (not an extension of a document)"));
        }
    }
    if let Some(components) = api.components.as_mut() {
        for (name, path, bounds) in LIMITS {
            match components
                .schemas
                .get_mut(*name)
                .and_then(|s| schema_at(s, path))
            {
                Some(schema) => bounds.iter().for_each(|b| apply(schema, *b)),
                None => missing.push(format!("{name}/{}", path.join("/"))),
            }
        }
    }
    if let Some(components) = api.components.as_mut() {
        components.schemas.values_mut().for_each(unsigned_formats);
    }
    for item in api.paths.paths.values_mut() {
        for operation in operations(item) {
            for p in operation.parameters.iter_mut().flatten() {
                if let RefOr::T(p) = p
                    && let Some(schema) = p.schema.as_mut()
                {
                    unsigned_formats(schema);
                }
            }
        }
    }
    for (at, param, bounds) in PARAMETER_LIMITS {
        let mut found = false;
        for (path, item) in api.paths.paths.iter_mut() {
            let applies = match at {
                Where::Under(prefix) => path.starts_with(*prefix),
                Where::At(exact) => path.as_str() == *exact,
            };
            if !applies {
                continue;
            }
            for operation in operations(item) {
                for p in operation.parameters.iter_mut().flatten() {
                    if let RefOr::T(p) = p
                        && p.name == *param
                        && let Some(schema) = p.schema.as_mut().and_then(|s| schema_at(s, &[]))
                    {
                        bounds.iter().for_each(|b| apply(schema, *b));
                        found = true;
                    }
                }
            }
        }
        if !found {
            missing.push(format!("{at:?} {param}"));
        }
    }
    api.servers = Some(vec![
        ServerBuilder::new()
            .url("http://127.0.0.1:8080")
            .description(Some(
                "`jouleplan serve` on its default address (`--addr` changes it)",
            ))
            .build(),
    ]);
    api.info.contact = Some(
        ContactBuilder::new()
            .name(Some("jouleplan maintainers"))
            .url(Some("http://127.0.0.1:8080/docs"))
            .build(),
    );
    api.security = Some(vec![
        SecurityRequirement::default(),
        SecurityRequirement::new("api_key", Vec::<String>::new()),
    ]);
    for (path, item) in api.paths.paths.iter_mut() {
        let v1 = path == "/v1" || path.starts_with("/v1/");
        for operation in operations(item) {
            // `/v1` inherits the document's "no key or the bearer key"; the rest is open.
            operation.security = if v1 { None } else { Some(Vec::new()) };
            operation
                .parameters
                .get_or_insert_with(Vec::new)
                .push(RefOr::T(request_id_parameter()));
            for response in operation.responses.responses.values_mut() {
                if let RefOr::T(response) = response {
                    response
                        .headers
                        .insert(REQUEST_ID.to_owned(), RefOr::T(request_id_header()));
                }
            }
            // After the request-id header: the server's own answers do not carry one.
            for (status, description) in SERVER_ANSWERS {
                operation
                    .responses
                    .responses
                    .entry(status.to_string())
                    .or_insert_with(|| RefOr::T(problem_response(description)));
            }
        }
    }
    missing
}

/// What the HTTP server answers itself, for any path, before routing (see the module
/// documentation).
pub const SERVER_ANSWERS: [(u16, &str); 2] = [
    (
        414,
        "The URI is longer than the server takes (65 534 bytes); answered by the server itself, \
         without `x-request-id`",
    ),
    (
        431,
        "Too many header fields, or the request line and headers together too large; answered \
         by the server itself, without `x-request-id`",
    ),
];

/// A problem-details response.
fn problem_response(description: &str) -> utoipa::openapi::Response {
    let content = utoipa::openapi::ContentBuilder::new()
        .schema(Some(utoipa::openapi::Ref::from_schema_name("Problem")))
        .build();
    utoipa::openapi::ResponseBuilder::new()
        .description(description)
        .content(super::PROBLEM_JSON, content)
        .build()
}

/// Writes the component schema `name`, an `allOf` of a referenced object schema (the planner's
/// document) and inline objects (the service's members), as one closed object; drops the
/// referenced schema when nothing else in the document refers to it. False when `name` is not
/// of that form.
fn close_extension(api: &mut OpenApi, name: &str) -> bool {
    let Some(components) = api.components.as_mut() else {
        return false;
    };
    let Some(RefOr::T(Schema::AllOf(all_of))) = components.schemas.get(name) else {
        return false;
    };
    let mut merged = utoipa::openapi::schema::Object::new();
    let mut referenced = Vec::new();
    for item in &all_of.items {
        let object = match item {
            RefOr::Ref(r) => {
                let Some(target) = r.ref_location.strip_prefix("#/components/schemas/") else {
                    return false;
                };
                referenced.push(target.to_owned());
                match components.schemas.get(target) {
                    Some(RefOr::T(Schema::Object(o))) => o,
                    _ => return false,
                }
            }
            RefOr::T(Schema::Object(o)) => o,
            RefOr::T(_) => return false,
        };
        merged.properties.extend(object.properties.clone());
        merged.required.extend(object.required.iter().cloned());
    }
    merged.schema_type = SchemaType::Type(Type::Object);
    merged.description = all_of.description.clone();
    merged.example = all_of.example.clone();
    merged.examples = all_of.examples.clone();
    merged.additional_properties = Some(Box::new(
        utoipa::openapi::schema::AdditionalProperties::FreeForm(false),
    ));
    components
        .schemas
        .insert(name.to_owned(), RefOr::T(Schema::Object(merged)));
    for target in referenced {
        let location = format!("\"#/components/schemas/{target}\"");
        if !serde_json::to_string(&*api).is_ok_and(|text| text.contains(&location))
            && let Some(components) = api.components.as_mut()
        {
            components.schemas.remove(&target);
        }
    }
    true
}

/// Declares every `int64` with `minimum: 0` in and below `schema` as `uint64` (utoipa's
/// rendering of `u64` and `usize`).
fn unsigned_formats(schema: &mut RefOr<Schema>) {
    let RefOr::T(schema) = schema else {
        return;
    };
    match schema {
        Schema::Object(o) => {
            let integer = match &o.schema_type {
                SchemaType::Type(t) => *t == Type::Integer,
                SchemaType::Array(types) => types.contains(&Type::Integer),
                SchemaType::AnyValue => false,
            };
            let unsigned = match o.minimum {
                Some(Number::Int(0) | Number::UInt(0)) => true,
                Some(Number::Float(f)) => f.abs() < f64::MIN_POSITIVE,
                _ => false,
            };
            let plain = matches!(
                o.format,
                None | Some(SchemaFormat::KnownFormat(KnownFormat::Int64))
            );
            if integer && unsigned && plain {
                o.format = Some(SchemaFormat::Custom("uint64".to_owned()));
                // `u64` and `usize` (64 bits on the targets served) take up to 2^64 - 1.
                o.maximum.get_or_insert(Number::UInt(usize::MAX));
            }
            o.properties.values_mut().for_each(unsigned_formats);
        }
        Schema::Array(a) => {
            if let ArrayItems::RefOrSchema(items) = &mut a.items {
                unsigned_formats(items);
            }
        }
        Schema::OneOf(o) => o.items.iter_mut().for_each(unsigned_formats),
        Schema::AllOf(o) => o.items.iter_mut().for_each(unsigned_formats),
        Schema::AnyOf(o) => o.items.iter_mut().for_each(unsigned_formats),
        _ => {}
    }
}

/// The schema at `path` below `schema` (properties by name, `items` for an array's items).
fn schema_at<'a>(schema: &'a mut RefOr<Schema>, path: &[&str]) -> Option<&'a mut Schema> {
    let RefOr::T(schema) = schema else {
        return None;
    };
    let Some((first, rest)) = path.split_first() else {
        return Some(schema);
    };
    let next = match (schema, *first) {
        (Schema::Array(array), "items") => match &mut array.items {
            ArrayItems::RefOrSchema(items) => items.as_mut(),
            ArrayItems::False => return None,
        },
        (Schema::Object(object), name) => object.properties.get_mut(name)?,
        _ => return None,
    };
    schema_at(next, rest)
}

fn apply(schema: &mut Schema, bound: Bound) {
    match schema {
        Schema::Object(o) => match bound {
            Min(v) => o.minimum = Some(Number::Float(v)),
            Above(v) => o.exclusive_minimum = Some(Number::Float(v)),
            Max(v) => o.maximum = Some(Number::Float(v)),
            MinInt(v) => o.minimum = Some(Number::UInt(v)),
            MaxInt(v) => o.maximum = Some(Number::UInt(v)),
            MinLength(v) => o.min_length = Some(v),
            MaxLength(v) => o.max_length = Some(v),
            Pattern(p) => o.pattern = Some(p.to_owned()),
            MaxSamples(n) => {
                let note = format!(
                    "A plan or cycle document holds at most {n} output samples (its longest move \
                     time or its takt over this period); stream longer series from \
                     `.../samples`."
                );
                o.description = Some(match o.description.take() {
                    Some(text) => format!("{text} {note}"),
                    None => note,
                });
            }
            MinItems(_) | MaxItems(_) => {}
        },
        Schema::Array(a) => match bound {
            MinItems(v) => a.min_items = Some(v),
            MaxItems(v) => a.max_items = Some(v),
            _ => {}
        },
        _ => {}
    }
}

/// The operations of a path item.
fn operations(item: &mut PathItem) -> impl Iterator<Item = &mut Operation> {
    [
        &mut item.get,
        &mut item.put,
        &mut item.post,
        &mut item.delete,
        &mut item.patch,
        &mut item.head,
        &mut item.options,
        &mut item.trace,
    ]
    .into_iter()
    .filter_map(Option::as_mut)
}

fn string_schema() -> ObjectBuilder {
    ObjectBuilder::new().schema_type(Type::String)
}

fn request_id_parameter() -> utoipa::openapi::path::Parameter {
    ParameterBuilder::new()
        .name(REQUEST_ID)
        .parameter_in(ParameterIn::Header)
        .required(Required::False)
        .description(Some(format!(
            "The request's id, echoed in the response's `x-request-id` and written in the \
             service's logs. Kept when it is 1 to {MAX_REQUEST_ID_LEN} printable ASCII \
             characters; any other value is replaced by a generated id (never rejected)."
        )))
        .schema(Some(string_schema()))
        .build()
}

fn request_id_header() -> utoipa::openapi::header::Header {
    HeaderBuilder::new()
        .schema(Some(string_schema().max_length(Some(MAX_REQUEST_ID_LEN))))
        .description(Some(
            "The request's id: the client's `x-request-id` if it was acceptable, otherwise a \
             generated one; the service's log lines of the request carry it",
        ))
        .build()
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_limit_finds_its_schema_or_parameter() {
        let mut api = super::super::routes().into_openapi();
        let missing = super::finish(&mut api);
        assert!(missing.is_empty(), "{missing:?}");
    }

    #[test]
    fn a_plan_or_cycle_body_is_one_closed_object_with_the_services_members() {
        let doc = serde_json::to_value(super::super::openapi()).unwrap();
        let schemas = &doc["components"]["schemas"];
        for name in super::CLOSED_EXTENSIONS {
            let schema = &schemas[name];
            assert_eq!(schema["type"], "object", "{name}");
            assert_eq!(schema["additionalProperties"], false, "{name}");
            assert!(schema.get("allOf").is_none(), "{name}");
            for member in ["dynamics", "model_version", "optimizer", "sample_period_s"] {
                assert!(
                    schema["properties"].get(member).is_some(),
                    "{name}.{member}"
                );
            }
            // The bound on the output samples, from the planner's constant.
            for period in ["sample_period_s", "control_period_s"] {
                let text = schema["properties"][period]["description"]
                    .as_str()
                    .unwrap();
                let bound = format!("at most {} output samples", super::MAX_SAMPLES);
                assert!(text.contains(&bound), "{name}.{period}: {text}");
            }
        }
        assert_eq!(
            schemas["PlanBody"]["required"],
            serde_json::json!(["start", "goal"])
        );
        assert_eq!(
            schemas["CycleBody"]["required"],
            serde_json::json!(["waypoints"])
        );
        // The planner's documents are not left behind unreferenced.
        assert!(schemas.get("PlanSpec").is_none() && schemas.get("CycleSpec").is_none());
    }

    #[test]
    fn every_operation_lists_the_servers_own_answers_as_problems() {
        let doc = serde_json::to_value(super::super::openapi()).unwrap();
        let mut seen = 0;
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, operation) in item.as_object().unwrap() {
                for (status, _) in super::SERVER_ANSWERS {
                    let response = &operation["responses"][status.to_string()];
                    let schema = &response["content"][super::super::PROBLEM_JSON]["schema"];
                    assert_eq!(
                        schema["$ref"], "#/components/schemas/Problem",
                        "{method} {path} {status}"
                    );
                    assert!(response["headers"].get(super::REQUEST_ID).is_none());
                }
                seen += 1;
            }
        }
        // Health, readiness and metrics among them.
        assert!(seen > 40, "{seen}");
        assert!(doc["paths"]["/healthz"]["get"]["responses"]["414"].is_object());
    }

    #[test]
    fn the_robot_id_pattern_says_what_robot_id_parse_accepts() {
        use crate::store::RobotId;
        use crate::store::ids::MAX_ROBOT_ID_LEN;
        assert!(super::ROBOT_ID_PATTERN.ends_with(&format!("{{0,{}}}$", MAX_ROBOT_ID_LEN - 1)));
        for ok in ["a", "0", "food-robot-6dof", &"a".repeat(MAX_ROBOT_ID_LEN)] {
            assert!(RobotId::parse(ok).is_ok(), "{ok}");
        }
        for bad in ["", "-a", "A", "a_b", &"a".repeat(MAX_ROBOT_ID_LEN + 1)] {
            assert!(RobotId::parse(bad).is_err(), "{bad}");
        }
    }
}
