//! A training body (`POST /v1/robots/{id}/datasets/{dataset_id}/train`): `parse_json` into a
//! JSON object, then `datasets::train_body` (the training request, `activate`, `on_restart`,
//! and `jobs::validate_request`).
#![no_main]

use jouleplan::service::datasets::train_body;
use jouleplan::service::extract::parse_json;
use libfuzzer_sys::fuzz_target;
use serde_json::{Map, Value};

fuzz_target!(|data: &[u8]| {
    if let Ok(body) = parse_json::<Map<String, Value>>(data) {
        let _ = train_body(body);
    }
});
