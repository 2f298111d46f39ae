//! The predictor's parameters in PyTorch layout (spec `predictor_checkpoint.md` §3), read from and
//! written to safetensors files with the authors' tensor names. Our own trained weights use the
//! same names and layout, so every loader accepts both.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

pub const INPUT: usize = 2;
pub const EMB: usize = 64;
pub const HID: usize = 128;
pub const OUT: usize = 5;
pub const X: usize = 3 * EMB;
pub const GATES: usize = 4 * HID;
/// Total parameter count of the model (spec §3).
pub const N_PARAMS: usize = 166_853;

/// All twelve tensors, PyTorch `[out, in]` layout, f32.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    pub weight_ih: Vec<f32>,
    pub weight_hh: Vec<f32>,
    pub bias_ih: Vec<f32>,
    pub bias_hh: Vec<f32>,
    pub in_w: Vec<f32>,
    pub in_b: Vec<f32>,
    pub ped_w: Vec<f32>,
    pub ped_b: Vec<f32>,
    pub veh_w: Vec<f32>,
    pub veh_b: Vec<f32>,
    pub out_w: Vec<f32>,
    pub out_b: Vec<f32>,
    /// Whether the network was trained with its three dropout layers (p = 0.5, the authors').
    /// A model trained without them (`predictor train --no-dropout`, metadata `dropout = "none"`)
    /// ignores dropout masks, so every inference mode gives its one deterministic prediction.
    pub trained_with_dropout: bool,
}

/// `(name, shape)` of every tensor, in the checkpoint's order.
pub const TENSORS: [(&str, &[usize]); 12] = [
    ("cell.weight_ih", &[GATES, X]),
    ("cell.weight_hh", &[GATES, HID]),
    ("cell.bias_ih", &[GATES]),
    ("cell.bias_hh", &[GATES]),
    ("input_embedding_layer.weight", &[EMB, INPUT]),
    ("input_embedding_layer.bias", &[EMB]),
    ("tensor_embedding_layer.weight", &[EMB, 8]),
    ("tensor_embedding_layer.bias", &[EMB]),
    ("output_layer.weight", &[OUT, HID]),
    ("output_layer.bias", &[OUT]),
    ("tensor_embedding_layer_veh.weight", &[EMB, 8]),
    ("tensor_embedding_layer_veh.bias", &[EMB]),
];

impl Params {
    pub fn tensors(&self) -> [&Vec<f32>; 12] {
        [
            &self.weight_ih,
            &self.weight_hh,
            &self.bias_ih,
            &self.bias_hh,
            &self.in_w,
            &self.in_b,
            &self.ped_w,
            &self.ped_b,
            &self.out_w,
            &self.out_b,
            &self.veh_w,
            &self.veh_b,
        ]
    }

    fn from_vec(mut v: Vec<Vec<f32>>) -> Params {
        let mut take = || v.remove(0);
        Params {
            weight_ih: take(),
            weight_hh: take(),
            bias_ih: take(),
            bias_hh: take(),
            in_w: take(),
            in_b: take(),
            ped_w: take(),
            ped_b: take(),
            out_w: take(),
            out_b: take(),
            veh_w: take(),
            veh_b: take(),
            trained_with_dropout: true,
        }
    }

    /// Reads a safetensors file with the PyTorch names (the `<name>.safetensors` files of
    /// `predictor_weights/`, or ours).
    pub fn load(path: &Path) -> anyhow::Result<Params> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read predictor weights {}", path.display()))?;
        Params::from_bytes(&bytes).with_context(|| format!("{}: not a PCG weight file", path.display()))
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Params> {
        let st = SafeTensors::deserialize(bytes)?;
        let mut out = Vec::with_capacity(12);
        for (name, shape) in TENSORS {
            let t = st.tensor(name).with_context(|| format!("missing tensor `{name}`"))?;
            if t.dtype() != Dtype::F32 {
                bail!("tensor `{name}` is {:?}, expected F32", t.dtype());
            }
            if t.shape() != shape {
                bail!("tensor `{name}` has shape {:?}, expected {:?}", t.shape(), shape);
            }
            let data: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            out.push(data);
        }
        let mut params = Params::from_vec(out);
        params.trained_with_dropout = st_metadata(bytes, "dropout").is_none_or(|v| v != "none");
        Ok(params)
    }

    /// Writes the PyTorch-named safetensors file; its `dropout` metadata entry comes from
    /// [`Params::trained_with_dropout`].
    pub fn save(&self, path: &Path, metadata: Option<HashMap<String, String>>) -> anyhow::Result<()> {
        let mut metadata = metadata.unwrap_or_default();
        metadata.insert("dropout".to_string(), if self.trained_with_dropout { "0.5" } else { "none" }.to_string());
        let bytes: Vec<Vec<u8>> = self.tensors().iter().map(|t| t.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
        let views: Vec<(String, TensorView<'_>)> = TENSORS
            .iter()
            .zip(&bytes)
            .map(|((name, shape), b)| Ok((name.to_string(), TensorView::new(Dtype::F32, shape.to_vec(), b)?)))
            .collect::<anyhow::Result<_>>()?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).ok();
        }
        safetensors::serialize_to_file(views, Some(metadata), path)?;
        Ok(())
    }

    pub fn n_params(&self) -> usize {
        self.tensors().iter().map(|t| t.len()).sum()
    }
}

/// The published and our own weight sets, by the names the CLI accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pretrained {
    /// The authors' UAW-PCG, epoch 175 (Table II; the RL env's uncertainty-aware predictor).
    UawPcg,
    /// The authors' ITSC-2023 PCG, epoch 181 (the RL env's uncertainty-unaware predictor).
    PcgItsc2023,
    /// Our UAW-PCG, trained with this crate (`predictor/weights/`).
    CrowdnavUawPcg,
    /// Our PCG, trained with this crate.
    CrowdnavPcg,
}

impl Pretrained {
    pub const ALL: [Pretrained; 4] = [Pretrained::UawPcg, Pretrained::PcgItsc2023, Pretrained::CrowdnavUawPcg, Pretrained::CrowdnavPcg];

    /// The names [`Pretrained::parse`] knows, for messages and help texts.
    pub fn names() -> String {
        Pretrained::ALL.map(|p| if p == Pretrained::PcgItsc2023 { format!("{} (alias pcg)", p.name()) } else { p.name().to_string() }).join(", ")
    }

    pub fn name(self) -> &'static str {
        match self {
            Pretrained::UawPcg => "uaw-pcg",
            Pretrained::PcgItsc2023 => "pcg-itsc2023",
            Pretrained::CrowdnavUawPcg => "crowdnav-uaw-pcg",
            Pretrained::CrowdnavPcg => "crowdnav-pcg",
        }
    }

    /// By name; `pcg` is an alias of `pcg-itsc2023`, the RL code's uncertainty-unaware PCG (the
    /// paper's NLL-only PCG e196 is not shipped).
    pub fn parse(name: &str) -> Option<Pretrained> {
        let name = if name == "pcg" { "pcg-itsc2023" } else { name };
        Pretrained::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Whether the model was trained with the Mahalanobis term (its covariances are meaningful).
    pub fn uncertainty_aware(self) -> bool {
        matches!(self, Pretrained::UawPcg | Pretrained::CrowdnavUawPcg)
    }

    /// Where the weights are: the authors' under `<data dir>/predictor_weights/`, ours next to
    /// this crate (compiled-in path, overridable with `CROWDNAV_PREDICTOR_WEIGHTS`).
    pub fn path(self, data_dir: &Path) -> PathBuf {
        match self {
            Pretrained::UawPcg => data_dir.join("predictor_weights/UAW-PCG/uawpcg_e175.safetensors"),
            Pretrained::PcgItsc2023 => data_dir.join("predictor_weights/PCG-ITSC2023/pcg_itsc2023_e181.safetensors"),
            Pretrained::CrowdnavUawPcg => own_weights_dir().join("crowdnav_uaw_pcg.safetensors"),
            Pretrained::CrowdnavPcg => own_weights_dir().join("crowdnav_pcg.safetensors"),
        }
    }
}

/// Our committed weights, compiled in so that an installed `crowdnav` has them too.
const CROWDNAV_UAW_PCG: &[u8] = include_bytes!("../weights/crowdnav_uaw_pcg.safetensors");
const CROWDNAV_PCG: &[u8] = include_bytes!("../weights/crowdnav_pcg.safetensors");

impl Pretrained {
    /// The parameters: ours from the compiled-in copy (or from `CROWDNAV_PREDICTOR_WEIGHTS` when
    /// set), the authors' from [`Pretrained::path`].
    pub fn load(self, data_dir: &Path) -> anyhow::Result<Params> {
        let embedded = match self {
            Pretrained::CrowdnavUawPcg => Some(CROWDNAV_UAW_PCG),
            Pretrained::CrowdnavPcg => Some(CROWDNAV_PCG),
            Pretrained::UawPcg | Pretrained::PcgItsc2023 => None,
        };
        match embedded.filter(|_| std::env::var_os("CROWDNAV_PREDICTOR_WEIGHTS").is_none()) {
            Some(bytes) => Params::from_bytes(bytes).with_context(|| format!("compiled-in `{}` weights", self.name())),
            None => Params::load(&self.path(data_dir)).with_context(|| match self {
                Pretrained::UawPcg | Pretrained::PcgItsc2023 => format!(
                    "`{}` is the authors' predictor, read from the data directory's predictor_weights/ ({}), which `crowdnav data fetch` does not \
                     download (it gets hbs.csv only): point --data or CROWDNAV_DATA_DIR at a directory that has both, or choose a compiled-in \
                     predictor ({}, {})",
                    self.name(),
                    data_dir.display(),
                    Pretrained::CrowdnavUawPcg.name(),
                    Pretrained::CrowdnavPcg.name()
                ),
                Pretrained::CrowdnavUawPcg | Pretrained::CrowdnavPcg => format!("`{}` weights", self.name()),
            }),
        }
    }
}

/// Directory of our committed weights (the source of the compiled-in copies).
pub fn own_weights_dir() -> PathBuf {
    std::env::var_os("CROWDNAV_PREDICTOR_WEIGHTS").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("weights"))
}

/// A `"true"`/`"false"` entry of a weight file's safetensors metadata.
pub fn metadata_flag(path: &Path, key: &str) -> Option<bool> {
    use std::io::Read;
    // Only the header: the 8-byte little-endian length, then that much JSON (the tensors after
    // it are never read).
    let mut f = std::fs::File::open(path).ok()?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).ok()?;
    let len = usize::try_from(u64::from_le_bytes(len)).ok().filter(|&n| n <= 100 << 20)?;
    let mut header = vec![0u8; len];
    f.read_exact(&mut header).ok()?;
    let header: serde_json::Value = serde_json::from_slice(&header).ok()?;
    header.get("__metadata__")?.get(key)?.as_str().map(|v| v == "true")
}

/// One entry of a safetensors file's metadata.
fn st_metadata(bytes: &[u8], key: &str) -> Option<String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata().as_ref()?.get(key).cloned()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Params {
        let v = TENSORS.iter().map(|(_, shape)| (0..shape.iter().product::<usize>()).map(|k| k as f32 * 1e-3).collect()).collect();
        Params::from_vec(v)
    }

    #[test]
    fn missing_authors_weights_say_where_they_are_read_from_and_what_else_to_choose() {
        let empty = std::env::temp_dir().join(format!("crowdnav-no-weights-{}", std::process::id()));
        let err = format!("{:#}", Pretrained::UawPcg.load(&empty).unwrap_err());
        assert!(err.contains("predictor_weights/") && err.contains("crowdnav data fetch") && err.contains("crowdnav-uaw-pcg"), "{err}");
        assert!(err.contains("uawpcg_e175.safetensors"), "the file itself is named: {err}");
    }

    #[test]
    fn the_dropout_metadata_survives_a_save_and_load() {
        let dir = std::env::temp_dir().join(format!("crowdnav-weights-{}", std::process::id()));
        let (with, without) = (dir.join("with.safetensors"), dir.join("without.safetensors"));
        tiny().save(&with, None).unwrap();
        Params { trained_with_dropout: false, ..tiny() }.save(&without, None).unwrap();
        assert!(Params::load(&with).unwrap().trained_with_dropout);
        let p = Params::load(&without).unwrap();
        assert!(!p.trained_with_dropout);
        assert_eq!(Params { trained_with_dropout: true, ..p }, tiny());
        std::fs::remove_dir_all(dir).ok();
    }
}
