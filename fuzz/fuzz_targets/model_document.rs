//! A model document, the way `POST /v1/robots/{id}/models` imports one
//! (`models::parse_document`: UTF-8, `parse_json`, `ModelDocument::check`) and the way the
//! service and the CLI load a stored one (`ModelDocument::from_json`). A document that passes
//! the check is a model the planner will evaluate: for a joint count a robot can have, it must
//! evaluate without panicking.
#![no_main]

use jouleplan::dynamics::{InverseDynamics, StateBatch};
use jouleplan::identify::model::ModelDocument;
use jouleplan::robot::MAX_JOINTS;
use jouleplan::service::models::parse_document;
use libfuzzer_sys::fuzz_target;

fn exercise(doc: &ModelDocument) {
    let n = doc.dof;
    // The service refuses a model whose joint count differs from its robot's.
    if n == 0 || n > MAX_JOINTS {
        return;
    }
    let (q, qd, qdd) = (vec![0.1; n], vec![-0.2; n], vec![0.3; n]);
    let mut tau = vec![0.0; n];
    doc.inverse_dynamics(&q, &qd, &qdd, &mut tau);
    let len = 3;
    let (q, qd, qdd) = (vec![0.1; n * len], vec![-0.2; n * len], vec![0.3; n * len]);
    let mut tau = vec![0.0; n * len];
    let mut scratch = Vec::new();
    doc.inverse_dynamics_batch(
        StateBatch::new(n, len, &q, &qd, &qdd),
        &mut tau,
        &mut scratch,
    );
    if let Some(domain) = doc.domain() {
        let _ = domain.ranges();
        let _ = domain.distance(&q[..n], &qd[..n]);
    }
}

fuzz_target!(|data: &[u8]| {
    if let Ok((_, doc)) = parse_document(data) {
        exercise(&doc);
    }
    if let Ok(text) = std::str::from_utf8(data)
        && let Ok(doc) = ModelDocument::from_json(text)
    {
        exercise(&doc);
    }
});
