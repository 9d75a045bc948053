//! Writing a dataset: the resumable parallel writer of the samples and the manifest, and the
//! contact sheet of its first samples.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use rayon::prelude::*;

use crate::contact::contact_sheet;
use crate::dataset::{
    manifest_path, read_manifest, sample_finished, sample_path, to_json, Dataset, Manifest,
    SampleMeta, TextureRecord, DATASET_FORMAT, DATASET_VERSION,
};
use crate::io::{encode_cost, write_atomic, write_gray16_png, write_gray8_png, write_rgb_png};
use crate::scene::{generate_scene, Scene, SynthConfig};
use crate::texture::TextureBank;
use crate::{Error, Result};

/// How to write a dataset.
#[derive(Debug, Clone)]
pub struct WriteOptions {
    /// The dataset folder (created if missing).
    pub out: PathBuf,
    /// Number of samples.
    pub count: usize,
    /// Dataset seed.
    pub seed: u64,
    /// The texture folder, or `procedural`, recorded in the manifest.
    pub texture_source: String,
    /// Samples shown in `contact_sheet.png` (0: no sheet).
    pub contact_sheet_samples: usize,
}

/// What a write did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteReport {
    /// Samples generated in this run.
    pub written: usize,
    /// Samples already on disk from an earlier run, skipped.
    pub skipped: usize,
    /// The contact sheet, when one was made.
    pub contact_sheet: Option<PathBuf>,
}

fn texture_records(bank: &TextureBank) -> Vec<TextureRecord> {
    bank.textures()
        .iter()
        .map(|t| TextureRecord {
            name: t.name.clone(),
            kind: t.kind.clone(),
            file: t.file.clone(),
            sha256: t.sha256.clone(),
            width: t.source_size.0,
            height: t.source_size.1,
        })
        .collect()
}

/// Writes one generated scene as sample `index` (meta file last).
pub fn write_sample(dir: &Path, index: usize, scene: &Scene, bank: &TextureBank) -> Result<()> {
    let (w, h) = (scene.labels.width(), scene.labels.height());
    for (pair, (pref, other)) in scene.patch_images.iter().enumerate() {
        let names = [
            crate::scene::patch_file_name(index as u64, pair, true),
            crate::scene::patch_file_name(index as u64, pair, false),
        ];
        write_rgb_png(&dir.join("samples").join(&names[0]), pref)?;
        write_rgb_png(&dir.join("samples").join(&names[1]), other)?;
    }
    write_rgb_png(&sample_path(dir, index, "image.png"), &scene.image)?;
    write_gray16_png(
        &sample_path(dir, index, "costmap.png"),
        w,
        h,
        scene.costmap.iter().map(|&c| encode_cost(c)).collect(),
    )?;
    write_gray8_png(
        &sample_path(dir, index, "labels.png"),
        w,
        h,
        scene.labels.labels().to_vec(),
    )?;
    let context_path = sample_path(dir, index, "context.json");
    let text = scene
        .context
        .to_json_string()
        .map_err(|source| Error::Context {
            path: context_path.clone(),
            source,
        })?;
    write_atomic(&context_path, text.as_bytes())?;
    let meta = SampleMeta {
        index,
        k: scene.costs_by_label.len(),
        roughness: scene.roughness,
        costs_by_label: scene.costs_by_label.clone(),
        kinds_by_label: scene
            .textures_by_label
            .iter()
            .map(|&t| bank.texture(t).kind.clone())
            .collect(),
        textures_by_label: scene
            .textures_by_label
            .iter()
            .map(|&t| bank.texture(t).name.clone())
            .collect(),
    };
    let meta_path = sample_path(dir, index, "meta.json");
    write_atomic(&meta_path, &to_json(&meta, &meta_path)?)
}

/// Generates and writes a dataset, in parallel (rayon), resuming a partial one: samples already
/// finished are skipped, so a rerun with the same arguments completes an interrupted run and
/// gives the same bytes. `on_sample` is called once per sample done (written or skipped), from
/// any thread, for a progress bar.
///
/// Errors when `opts.out` holds a dataset made with another config, seed or texture bank.
pub fn write_dataset(
    bank: &TextureBank,
    cfg: &SynthConfig,
    opts: &WriteOptions,
    on_sample: &(dyn Fn() + Sync),
) -> Result<WriteReport> {
    cfg.validate()?;
    if bank.kinds().len() < cfg.k_min {
        return Err(Error::TooFewKinds {
            available: bank.kinds().len(),
            needed: cfg.k_min,
        });
    }
    let dir = &opts.out;
    let samples_dir = dir.join("samples");
    std::fs::create_dir_all(&samples_dir).map_err(|source| Error::Io {
        action: "cannot create dataset folder",
        path: samples_dir.clone(),
        source,
    })?;
    let mut manifest = Manifest {
        format: DATASET_FORMAT.to_owned(),
        version: DATASET_VERSION,
        generator: format!("spacer-synth {}", env!("CARGO_PKG_VERSION")),
        seed: opts.seed,
        count: opts.count,
        complete: false,
        texture_source: opts.texture_source.clone(),
        config: cfg.clone(),
        kinds: bank.kinds().to_vec(),
        textures: texture_records(bank),
    };
    let mpath = manifest_path(dir);
    if mpath.exists() {
        check_resumable(dir, &manifest)?;
    }
    write_atomic(&mpath, &to_json(&manifest, &mpath)?)?;
    let cpath = dir.join("config.json");
    write_atomic(&cpath, &to_json(cfg, &cpath)?)?;

    let pending: Vec<usize> = (0..opts.count)
        .filter(|&i| {
            let done = sample_finished(dir, i);
            if done {
                on_sample();
            }
            !done
        })
        .collect();
    let skipped = opts.count - pending.len();
    write_pending(bank, cfg, opts, &pending, on_sample)?;
    manifest.complete = true;
    write_atomic(&mpath, &to_json(&manifest, &mpath)?)?;
    let sheet_path = if opts.contact_sheet_samples > 0 && opts.count > 0 {
        let dataset = Dataset::open(dir)?;
        let sheet = contact_sheet(&dataset, opts.contact_sheet_samples)?;
        let path = dir.join("contact_sheet.png");
        write_rgb_png(&path, &sheet)?;
        Some(path)
    } else {
        None
    };
    Ok(WriteReport {
        written: pending.len(),
        skipped,
        contact_sheet: sheet_path,
    })
}

/// Checks that the dataset already in `dir` was made with the config, seed and texture bank of
/// `manifest`, so that resuming it completes the same dataset.
fn check_resumable(dir: &Path, manifest: &Manifest) -> Result<()> {
    let old = read_manifest(dir)?;
    let mismatch = |what: &str| Error::ManifestMismatch {
        path: dir.to_owned(),
        what: what.to_owned(),
    };
    if old.seed != manifest.seed {
        return Err(mismatch(&format!(
            "seed ({} there, {} now)",
            old.seed, manifest.seed
        )));
    }
    if old.config != manifest.config {
        return Err(mismatch("config"));
    }
    let sums = |m: &Manifest| {
        m.textures
            .iter()
            .map(|t| (t.name.clone(), t.sha256.clone()))
            .collect::<Vec<_>>()
    };
    if sums(&old) != sums(manifest) {
        return Err(mismatch("texture bank (names or SHA-256 differ)"));
    }
    Ok(())
}

/// Generates and writes the samples `pending`, in parallel; the first error stops the others.
fn write_pending(
    bank: &TextureBank,
    cfg: &SynthConfig,
    opts: &WriteOptions,
    pending: &[usize],
    on_sample: &(dyn Fn() + Sync),
) -> Result<()> {
    let dir = &opts.out;
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<Error>> = Mutex::new(None);
    pending.par_iter().for_each(|&i| {
        if failed.load(Ordering::Relaxed) {
            return;
        }
        let result = generate_scene(bank, cfg, opts.seed, i as u64)
            .and_then(|scene| write_sample(dir, i, &scene, bank));
        match result {
            Ok(()) => on_sample(),
            Err(e) => {
                failed.store(true, Ordering::Relaxed);
                if let Ok(mut slot) = first_error.lock() {
                    slot.get_or_insert(e);
                }
            }
        }
    });
    match first_error.into_inner().ok().flatten() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}
