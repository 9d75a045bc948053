//! Procedural segmentation masks, texture banks and synthetic SPACER training scenes.
//!
//! The paper's "Data Curation" (steps 1 to 7) as a deterministic, resumable dataset generator:
//! diamond-square masks ([`generate_label_map`]), texture banks of photos or procedural textures
//! ([`TextureBank`], [`procedural_bank`]), scenes with their Bradley-Terry scaled preference
//! contexts ([`generate_scene`]), the on-disk dataset ([`write_dataset`], [`Dataset`]) and an
//! independent check of it ([`check_dataset`]). See `docs/SYNTH.md`.
#![deny(missing_docs)]

mod check;
mod contact;
mod dataset;
mod error;
mod heightmap;
mod io;
mod masks;
mod procedural;
mod scene;
mod texture;
mod write;

pub use check::{check_dataset, CheckReport, STRENGTH_TOLERANCE};
pub use contact::contact_sheet;
pub use dataset::{
    read_manifest, sample_finished, sample_path, Dataset, Manifest, Sample, SampleMeta,
    TextureRecord, DATASET_FORMAT, DATASET_VERSION,
};
pub use error::{Error, Result};
pub use heightmap::{diamond_square, level_for_side, Heightmap};
pub use io::{decode_cost, encode_cost};
pub use masks::{generate_label_map, IntegralImage, LabelMap, MaskConfig};
pub use procedural::{procedural_bank, procedural_kind_names};
pub use scene::{
    generate_scene, patch_file_name, sample_rng, PatchSource, Scene, SynthConfig,
    SYNTH_CONFIG_VERSION,
};
pub use texture::{
    kind_from_file_name, sha256_hex, AugmentConfig, Texture, TextureBank, TextureView,
    MIN_TEXTURE_SIDE_PX,
};
pub use write::{write_dataset, write_sample, WriteOptions, WriteReport};
