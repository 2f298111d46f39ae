//! The policy spec: written with every checkpoint, read back exactly, and recovered from the
//! checkpoints of format 1 that stored only the training config.

use crowdnav_checkpoint::Manifest;
use crowdnav_env::{EnvConfig, PredictionMode};
use crowdnav_policy::{InputFrame, Network, PolicySpec, PredictorRef};
use crowdnav_predictor::DropoutMode;

fn format1() -> Manifest {
    serde_json::from_str(include_str!("../fixtures/manifest_format1.json")).unwrap()
}

#[test]
fn a_format_1_manifest_gives_the_spec_its_training_config_implied() {
    // results/table3/drl-uaw-pcg-ours/seed-1: fast network, ego frame, our UAW-PCG, dropout off.
    let spec = PolicySpec::of_manifest(&format1()).unwrap();
    let want = Network::Fast.config(42).with_input_frame(InputFrame::Ego);
    assert_eq!(spec.network, want);
    assert_eq!(spec.predictor, Some(PredictorRef { name: "crowdnav-uaw-pcg".into(), dropout: DropoutMode::Off }));
    assert_eq!((spec.env.prediction, spec.env.uncertainty_aware), (PredictionMode::Inferred, true));
    assert_eq!(spec.env.time_step, 0.5);
}

#[test]
fn a_spec_survives_its_manifest_and_a_newer_one_is_refused_by_version() {
    let spec = PolicySpec::of_manifest(&format1()).unwrap();
    let mut m = format1();
    m.format = crowdnav_checkpoint::FORMAT;
    m.policy = Some(serde_json::to_value(&spec).unwrap());
    // The training config is provenance only once a spec is there.
    m.config_toml = "[run]\nrenamed_field = 1\n".into();
    let text = serde_json::to_string(&m).unwrap();
    let back = PolicySpec::of_manifest(&serde_json::from_str(&text).unwrap()).unwrap();
    assert_eq!(back, spec);

    let mut newer = m.clone();
    newer.policy.as_mut().unwrap()["format"] = serde_json::json!(PolicySpec::FORMAT + 1);
    let err = PolicySpec::of_manifest(&newer).unwrap_err().to_string();
    assert!(err.contains("newer than this build"), "{err}");

    let mut renamed = m;
    let p = renamed.policy.as_mut().unwrap();
    p["environment"] = p["env"].take();
    p.as_object_mut().unwrap().remove("env");
    let err = format!("{:#}", PolicySpec::of_manifest(&renamed).unwrap_err());
    assert!(err.contains("environment") || err.contains("env"), "{err}");
}

#[test]
fn a_spec_whose_parts_disagree_is_refused() {
    let env = EnvConfig::default();
    let err = PolicySpec::new(Network::Fast.config(14), env.clone(), None).unwrap_err().to_string();
    assert!(err.contains("14 features") && err.contains("gives 2"), "{err}");
    let predictor = Some(PredictorRef { name: "uaw-pcg".into(), dropout: DropoutMode::On });
    let err = PolicySpec::new(Network::Fast.config(2), env, predictor).unwrap_err().to_string();
    assert!(err.contains("predictor"), "{err}");
}
