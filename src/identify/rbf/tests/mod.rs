//! Tests of the RBF model: the agreement of every evaluation path and form with an
//! independent reference ([`eval`]), the fit ([`fit`]) and the physics identities
//! ([`physics`]).

mod eval;
mod fit;
mod physics;
mod reference;

use crate::identify::model::{ModelBody, ModelDocument};
use crate::identify::rbf::RbfModel;

/// The shipped model (`fixtures/models`).
fn fixture() -> RbfModel {
    let doc = ModelDocument::from_json(include_str!(
        "../../../../fixtures/models/food-robot-6dof.json"
    ))
    .expect("fixture model");
    match doc.model {
        ModelBody::Rbf(m) => *m,
        _ => panic!("the fixture is an RBF model"),
    }
}
