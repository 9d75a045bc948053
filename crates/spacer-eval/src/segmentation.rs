//! The segmentation baseline: a small candle network that predicts the synthetic texture kind of
//! every latent cell from the frozen encoder's latents, trained on the same synthetic data as
//! SPACER, then given the absolute cost of the operator's clicked patches.
//!
//! At evaluation the network's kinds mean nothing to the real classes, so each kind gets a cost
//! from the clicks: `cost(kind) = sum_i p_i(kind) c_i / sum_i p_i(kind)`, with `p_i` the mean
//! kind distribution over clicked patch `i` and `c_i` that patch's true cost (more information
//! than SPACER gets, as in the paper). A kind no click resembles takes the mean click cost. The
//! weighted map is `sum_k p(kind) cost(kind)` per cell, the argmax map the cost of the most
//! probable kind (the paper's "weighted" and "argmax" cost assignments).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Conv2dConfig, Optimizer, VarBuilder, VarMap};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use spacer_nn::TinyAutoencoder;

use crate::clicks::Click;
use crate::error::{Error, Result};

/// The encoder's stride.
const CELL: usize = 8;

/// Training settings of the baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegConfig {
    /// Synthetic scenes used (the first ones of the dataset).
    pub max_scenes: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// Scenes per step.
    pub batch: usize,
    /// AdamW learning rate.
    pub lr: f64,
    /// Hidden channels of the two 3x3 convolutions.
    pub hidden: usize,
    /// Seed of initialisation and batch order.
    pub seed: u64,
}

impl Default for SegConfig {
    fn default() -> Self {
        SegConfig {
            max_scenes: 320,
            steps: 1500,
            batch: 16,
            lr: 2e-3,
            hidden: 64,
            seed: 0,
        }
    }
}

impl SegConfig {
    /// The settings of `--quick`.
    pub(crate) fn quick(seed: u64) -> Self {
        SegConfig {
            max_scenes: 48,
            steps: 300,
            seed,
            ..SegConfig::default()
        }
    }
}

/// What is stored beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SegMeta {
    version: u32,
    config: SegConfig,
    dataset: String,
    dataset_seed: u64,
    dataset_count: usize,
    kinds: Vec<String>,
    latent_channels: usize,
    channel_mean: Vec<f32>,
    channel_std: Vec<f32>,
    final_loss: f32,
    train_accuracy: f32,
}

const SEG_META_VERSION: u32 = 1;

/// The trained baseline network.
pub(crate) struct SegmentationBaseline {
    meta: SegMeta,
    net: SegNet,
}

impl std::fmt::Debug for SegmentationBaseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegmentationBaseline")
            .field("kinds", &self.meta.kinds)
            .field("final_loss", &self.meta.final_loss)
            .finish()
    }
}

struct SegNet {
    c1: candle_nn::Conv2d,
    c2: candle_nn::Conv2d,
    c3: candle_nn::Conv2d,
}

impl SegNet {
    fn new(vb: VarBuilder, in_c: usize, hidden: usize, kinds: usize) -> candle_core::Result<Self> {
        let pad = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(SegNet {
            c1: candle_nn::conv2d(in_c, hidden, 3, pad, vb.pp("c1"))?,
            c2: candle_nn::conv2d(hidden, hidden, 3, pad, vb.pp("c2"))?,
            c3: candle_nn::conv2d(hidden, kinds, 1, Conv2dConfig::default(), vb.pp("c3"))?,
        })
    }

    /// Logits `(b, kinds, h, w)` of standardised NCHW latents.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.c1.forward(x)?.relu()?;
        let x = self.c2.forward(&x)?.relu()?;
        self.c3.forward(&x)
    }
}

/// One training scene: standardisation happens later.
struct SceneCells {
    latents: Tensor,
    targets: Vec<u32>,
}

/// Re-initialises every variable from a seeded generator (candle's own initialisers are not
/// seeded), uniform with Kaiming's fan-in bound, in name order.
fn seeded_init(varmap: &VarMap, seed: u64) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::Config("variable map lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var: &Var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if name.ends_with("bias") {
            vec![0.0; n]
        } else {
            let fan_in: usize = dims.iter().skip(1).product::<usize>().max(1);
            let bound = (6.0 / fan_in as f32).sqrt();
            (0..n).map(|_| rng.gen_range(-bound..bound)).collect()
        };
        var.set(&Tensor::from_vec(values, dims, &Device::Cpu)?)?;
    }
    Ok(())
}

/// Encodes an RGB image to NHWC latents `(1, h/8, w/8, c)`.
pub(crate) fn encode_image(vae: &TinyAutoencoder, image: &image::RgbImage) -> Result<Tensor> {
    spacer_model::encode_image(vae, image).map_err(|e| Error::Method {
        method: "frozen encoder".into(),
        image: format!("{}x{}", image.width(), image.height()),
        source: Box::new(e),
    })
}

impl SegmentationBaseline {
    /// The kinds the network predicts.
    pub(crate) fn kinds(&self) -> &[String] {
        &self.meta.kinds
    }

    /// The final training loss and accuracy on the training cells.
    pub(crate) fn training_summary(&self) -> (f32, f32) {
        (self.meta.final_loss, self.meta.train_accuracy)
    }

    /// Loads a cached network from `dir` if its metadata matches, else trains one on the
    /// synthetic dataset at `data_dir` and writes it to `dir`.
    pub(crate) fn load_or_train(
        vae: &TinyAutoencoder,
        data_dir: &Path,
        dir: &Path,
        cfg: &SegConfig,
    ) -> Result<Self> {
        let dataset = spacer_synth::Dataset::open(data_dir).map_err(|source| Error::Synth {
            what: format!(
                "cannot open the synthetic dataset {} for the segmentation baseline",
                data_dir.display()
            ),
            hint: "; generate it with `cargo xtask synth` or pass --synth-data DIR",
            source: Box::new(source),
        })?;
        let manifest = dataset.manifest();
        let meta_path = dir.join("meta.json");
        let weights_path = dir.join("weights.safetensors");
        if let (Ok(text), true) = (std::fs::read_to_string(&meta_path), weights_path.is_file()) {
            if let Ok(meta) = serde_json::from_str::<SegMeta>(&text) {
                if meta.version == SEG_META_VERSION
                    && meta.config == *cfg
                    && meta.dataset_seed == manifest.seed
                    && meta.dataset_count == manifest.count
                    && meta.kinds == manifest.kinds
                {
                    let mut varmap = VarMap::new();
                    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
                    let net = SegNet::new(vb, meta.latent_channels, cfg.hidden, meta.kinds.len())?;
                    varmap.load(&weights_path)?;
                    tracing::info!(dir = %dir.display(), "loaded the cached segmentation baseline");
                    return Ok(SegmentationBaseline { meta, net });
                }
            }
        }
        let model = Self::train(vae, &dataset, cfg)?;
        model.save(dir)?;
        Ok(model)
    }

    fn train(
        vae: &TinyAutoencoder,
        dataset: &spacer_synth::Dataset,
        cfg: &SegConfig,
    ) -> Result<Self> {
        let manifest = dataset.manifest();
        let kinds = manifest.kinds.clone();
        if kinds.len() < 2 {
            return Err(Error::Config(format!(
                "the synthetic dataset {} has {} texture kinds; the baseline needs at least 2",
                dataset.dir().display(),
                kinds.len()
            )));
        }
        let n = dataset.len().min(cfg.max_scenes);
        if n == 0 || cfg.batch == 0 || cfg.steps == 0 {
            return Err(Error::Config(
                "the segmentation baseline needs scenes, a batch and steps".into(),
            ));
        }
        tracing::info!(
            scenes = n,
            steps = cfg.steps,
            "training the segmentation baseline"
        );
        let kind_index: HashMap<&str, u32> = kinds
            .iter()
            .enumerate()
            .map(|(i, k)| (k.as_str(), i as u32))
            .collect();
        let mut scenes = Vec::with_capacity(n);
        for i in 0..n {
            let s = dataset.get(i).map_err(|source| Error::Synth {
                what: format!("synthetic sample {i}"),
                hint: "",
                source: Box::new(source),
            })?;
            scenes.push(scene_cells(vae, &s, kinds.len(), &kind_index)?);
        }
        let c = scenes[0].latents.dims4()?.3;
        // Per-channel standardisation from the training latents.
        let (mean, std) = channel_stats(&scenes, c)?;
        let channel_mean = mean.to_vec1::<f32>()?;
        let channel_std = std.to_vec1::<f32>()?;

        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = SegNet::new(vb, c, cfg.hidden, kinds.len())?;
        seeded_init(&varmap, cfg.seed)?;
        let final_loss = fit(&net, &varmap, &scenes, (&mean, &std), kinds.len(), cfg)?;
        // Accuracy on the training cells.
        let train_accuracy = train_accuracy(&net, &scenes, &mean, &std)?;
        tracing::info!(final_loss, train_accuracy, "segmentation baseline trained");
        Ok(SegmentationBaseline {
            meta: SegMeta {
                version: SEG_META_VERSION,
                config: cfg.clone(),
                dataset: dataset.dir().display().to_string(),
                dataset_seed: manifest.seed,
                dataset_count: manifest.count,
                kinds,
                latent_channels: c,
                channel_mean,
                channel_std,
                final_loss,
                train_accuracy,
            },
            net,
        })
    }

    fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let tmp_weights = dir.join(".weights.safetensors.tmp");
        let vars = self.named_vars();
        candle_core::safetensors::save(&vars, &tmp_weights)?;
        std::fs::rename(&tmp_weights, dir.join("weights.safetensors"))
            .map_err(|e| Error::io(dir, e))?;
        let text = serde_json::to_string_pretty(&self.meta).map_err(|source| Error::Json {
            path: dir.join("meta.json"),
            source,
        })?;
        write_atomic(&dir.join("meta.json"), text.as_bytes())
    }

    fn named_vars(&self) -> HashMap<String, Tensor> {
        let mut m = HashMap::new();
        for (name, conv) in [
            ("c1", &self.net.c1),
            ("c2", &self.net.c2),
            ("c3", &self.net.c3),
        ] {
            m.insert(format!("{name}.weight"), conv.weight().clone());
            if let Some(b) = conv.bias() {
                m.insert(format!("{name}.bias"), b.clone());
            }
        }
        m
    }

    /// Kind probabilities `(h * w, kinds)` per latent cell of NHWC latents `(1, h, w, c)`.
    pub(crate) fn cell_probabilities(
        &self,
        latents: &Tensor,
    ) -> Result<(usize, usize, Vec<Vec<f32>>)> {
        let (_, h, w, _) = latents.dims4()?;
        let dev = Device::Cpu;
        let mean = Tensor::new(self.meta.channel_mean.as_slice(), &dev)?;
        let std = Tensor::new(self.meta.channel_std.as_slice(), &dev)?;
        let x = standardise(latents, &mean, &std)?;
        let probs = candle_nn::ops::softmax(&self.net.forward(&x)?, 1)?
            .permute((0, 2, 3, 1))?
            .reshape((h * w, self.meta.kinds.len()))?
            .to_vec2::<f32>()?;
        Ok((w, h, probs))
    }

    /// The weighted and argmax cell costmaps `(w, h, weighted, argmax)` for latents and the
    /// operator's clicks with their true costs.
    pub(crate) fn cell_costs(
        &self,
        latents: &Tensor,
        clicks: &[(Click, f32)],
    ) -> Result<(usize, usize, Vec<f32>, Vec<f32>)> {
        let (w, h, probs) = self.cell_probabilities(latents)?;
        let k = self.meta.kinds.len();
        let mut num = vec![0f64; k];
        let mut den = vec![0f64; k];
        for (click, cost) in clicks {
            let x0 = (click.x as usize / CELL).min(w - 1);
            let y0 = (click.y as usize / CELL).min(h - 1);
            let x1 = (click.x as usize + click.size as usize)
                .div_ceil(CELL)
                .clamp(x0 + 1, w);
            let y1 = (click.y as usize + click.size as usize)
                .div_ceil(CELL)
                .clamp(y0 + 1, h);
            let cells = ((x1 - x0) * (y1 - y0)) as f64;
            for cy in y0..y1 {
                for cx in x0..x1 {
                    for (kk, p) in probs[cy * w + cx].iter().enumerate() {
                        num[kk] += *p as f64 * *cost as f64 / cells;
                        den[kk] += *p as f64 / cells;
                    }
                }
            }
        }
        let mean_click = if clicks.is_empty() {
            0.5
        } else {
            clicks.iter().map(|(_, c)| *c as f64).sum::<f64>() / clicks.len() as f64
        };
        let kind_cost: Vec<f32> = (0..k)
            .map(|kk| {
                if den[kk] > 1e-6 {
                    (num[kk] / den[kk]) as f32
                } else {
                    mean_click as f32
                }
            })
            .collect();
        let mut weighted = Vec::with_capacity(w * h);
        let mut argmax = Vec::with_capacity(w * h);
        for p in &probs {
            weighted.push(p.iter().zip(&kind_cost).map(|(a, b)| a * b).sum());
            let best = p
                .iter()
                .enumerate()
                .fold((0usize, f32::NEG_INFINITY), |a, (kk, &v)| {
                    if v > a.1 {
                        (kk, v)
                    } else {
                        a
                    }
                });
            argmax.push(kind_cost[best.0]);
        }
        Ok((w, h, weighted, argmax))
    }
}

/// `(x - mean) / std` per channel of NHWC latents, returned NCHW.
fn standardise(latents: &Tensor, mean: &Tensor, std: &Tensor) -> candle_core::Result<Tensor> {
    latents
        .broadcast_sub(mean)?
        .broadcast_div(std)?
        .permute((0, 3, 1, 2))?
        .contiguous()
}

/// Writes bytes atomically ([`spacer_io::write_atomic`]), creating the folder first.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    Ok(spacer_io::write_atomic(path, bytes)?)
}

/// One synthetic scene's latents and the majority kind of each latent cell (of `n_kinds`,
/// numbered by `kind_index`).
fn scene_cells(
    vae: &TinyAutoencoder,
    s: &spacer_synth::Sample,
    n_kinds: usize,
    kind_index: &HashMap<&str, u32>,
) -> Result<SceneCells> {
    let latents = encode_image(vae, &s.image)?;
    let (_, h, w, _) = latents.dims4()?;
    let (iw, ih) = (s.size.0 as usize, s.size.1 as usize);
    let mut targets = Vec::with_capacity(h * w);
    for cy in 0..h {
        for cx in 0..w {
            let mut counts = vec![0u32; n_kinds];
            for y in cy * CELL..((cy + 1) * CELL).min(ih) {
                for x in cx * CELL..((cx + 1) * CELL).min(iw) {
                    let label = s.labels[y * iw + x] as usize;
                    let kind = s
                        .kinds_by_label
                        .get(label)
                        .and_then(|k| kind_index.get(k.as_str()))
                        .copied();
                    if let Some(k) = kind {
                        counts[k as usize] += 1;
                    }
                }
            }
            let best =
                counts.iter().enumerate().fold(
                    (0usize, 0u32),
                    |a, (k, &c)| if c > a.1 { (k, c) } else { a },
                );
            targets.push(best.0 as u32);
        }
    }
    Ok(SceneCells { latents, targets })
}

/// The per-channel mean and standard deviation (at least 1e-4) of the scenes' latents with
/// `c` channels.
fn channel_stats(scenes: &[SceneCells], c: usize) -> Result<(Tensor, Tensor)> {
    let all = Tensor::cat(
        &scenes
            .iter()
            .map(|s| s.latents.reshape(((), c)))
            .collect::<candle_core::Result<Vec<_>>>()?,
        0,
    )?;
    let mean = all.mean(0)?;
    let std = all
        .broadcast_sub(&mean)?
        .sqr()?
        .mean(0)?
        .sqrt()?
        .clamp(1e-4, 1e9)?;
    Ok((mean, std))
}

/// Trains `net` (whose variables are `varmap`'s) for `cfg.steps` AdamW steps on seeded
/// shuffled batches of the standardised scenes; returns the last logged loss.
fn fit(
    net: &SegNet,
    varmap: &VarMap,
    scenes: &[SceneCells],
    (mean, std): (&Tensor, &Tensor),
    k: usize,
    cfg: &SegConfig,
) -> Result<f32> {
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            weight_decay: 1e-4,
            ..Default::default()
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5e9);
    let mut order: Vec<usize> = (0..scenes.len()).collect();
    let mut cursor = order.len();
    let mut final_loss = f32::NAN;
    for step in 0..cfg.steps {
        let mut xs = Vec::with_capacity(cfg.batch);
        let mut ys = Vec::with_capacity(cfg.batch);
        for _ in 0..cfg.batch {
            if cursor == order.len() {
                order.shuffle(&mut rng);
                cursor = 0;
            }
            let s = &scenes[order[cursor]];
            cursor += 1;
            xs.push(s.latents.clone());
            ys.extend_from_slice(&s.targets);
        }
        let x = standardise(&Tensor::cat(&xs, 0)?, mean, std)?;
        let logits = net.forward(&x)?;
        let logits = logits.permute((0, 2, 3, 1))?.reshape(((), k))?;
        let y = Tensor::from_vec(ys, logits.dim(0)?, &Device::Cpu)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &y)?;
        opt.backward_step(&loss)?;
        if step + 1 == cfg.steps || step % 100 == 0 {
            final_loss = loss.to_scalar::<f32>()?;
            tracing::debug!(step, loss = final_loss, "segmentation baseline");
        }
    }
    Ok(final_loss)
}

/// The share of the scenes' cells whose predicted kind is their majority kind.
fn train_accuracy(net: &SegNet, scenes: &[SceneCells], mean: &Tensor, std: &Tensor) -> Result<f32> {
    let mut correct = 0usize;
    let mut total = 0usize;
    for s in scenes {
        let x = standardise(&s.latents, mean, std)?;
        let pred = net
            .forward(&x)?
            .argmax(1)?
            .flatten_all()?
            .to_vec1::<u32>()?;
        correct += pred.iter().zip(&s.targets).filter(|(a, b)| a == b).count();
        total += s.targets.len();
    }
    Ok(correct as f32 / total.max(1) as f32)
}
