//! The Dockerfile's dependency-caching stage builds a stub crate from the real manifest; cargo
//! refuses a manifest whose declared targets have no file, so the stub must create one for
//! every `[[bench]]` (this broke once, unnoticed, as there is no Docker engine in CI).

#[test]
fn dockerfile_stub_creates_every_declared_bench() {
    let manifest = include_str!("../Cargo.toml");
    let dockerfile = include_str!("../Dockerfile");
    let benches: Vec<&str> = manifest
        .split("[[bench]]")
        .skip(1)
        .filter_map(|section| {
            let line = section
                .lines()
                .find(|l| l.trim_start().starts_with("name"))?;
            line.split('"').nth(1)
        })
        .collect();
    assert!(!benches.is_empty(), "no [[bench]] found in Cargo.toml");
    let stub = dockerfile
        .lines()
        .find(|l| l.contains("for b in") && l.contains("benches/$b.rs"))
        .expect("the Dockerfile's stub loop over the benches");
    let listed: Vec<&str> = stub
        .split("for b in")
        .nth(1)
        .and_then(|rest| rest.split(';').next())
        .map(|names| names.split_whitespace().collect())
        .unwrap_or_default();
    for bench in &benches {
        assert!(
            listed.contains(bench),
            "the Dockerfile's stub does not create benches/{bench}.rs (it lists {listed:?})"
        );
    }
}
