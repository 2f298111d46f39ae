//! Locating the shared dataset, weights and golden files.

use std::sync::{Arc, OnceLock};

use crowdnav_env::data_dir;
use crowdnav_predictor::data::WindowSet;
use crowdnav_predictor::{Params, Pretrained};

pub use crowdnav_env::testkit::{data_dir, golden_dir};

/// The named weights as the CLI loads them (ours from the compiled-in copy).
pub fn params(p: Pretrained) -> Params {
    p.load(&data_dir()).expect("published weights load")
}

pub fn windows() -> Arc<WindowSet> {
    static SET: OnceLock<Arc<WindowSet>> = OnceLock::new();
    SET.get_or_init(|| Arc::new(WindowSet::load(&data_dir().join(data_dir::HBS_FILE)).expect("hbs.csv loads"))).clone()
}

pub fn golden() -> serde_json::Value {
    let path = golden_dir().join("predictor/uawpcg_testpath_dropout_off.json");
    serde_json::from_str(&std::fs::read_to_string(&path).expect("golden predictor file")).expect("golden json")
}

pub fn f(v: &serde_json::Value) -> f32 {
    v.as_f64().expect("number") as f32
}

pub fn vec2(v: &serde_json::Value) -> [f32; 2] {
    [f(&v[0]), f(&v[1])]
}

pub fn vec8(v: &serde_json::Value) -> [f32; 8] {
    std::array::from_fn(|k| f(&v[k]))
}
