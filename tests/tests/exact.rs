use common::exact::Exact;
use common::params::Params;
use common::scenario::ScenarioSpec;
use std::path::Path;

fn setup(name: &str) -> common::scenario::Setup {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(format!("{name}.json"));
    ScenarioSpec::from_file(&path).unwrap().build().unwrap()
}

#[test]
fn j_at_zero_matches_the_reference() {
    let s = setup("paper-path-planning");
    let j = Exact::new(&s).objective(&Params::zeros(s.n(), s.dim()));
    println!("J(0) = {j:.9}");
    assert!((j - -2.594085).abs() < 5e-7, "J(0) = {j}");
}
