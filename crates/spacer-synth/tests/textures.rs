//! Texture banks from folders: kinds, checksums and clear errors.

use std::path::PathBuf;

use spacer_synth::{Error, TextureBank};

/// The texture photos: `SPACER_TEXTURES`, else `textures` of the shared material when it is
/// there (`SPACER_SHARED`, else `shared` beside the workspace), else the committed fixtures.
fn shared_or_fixture_textures() -> PathBuf {
    if let Some(dir) = std::env::var_os("SPACER_TEXTURES").filter(|v| !v.is_empty()) {
        return PathBuf::from(dir);
    }
    let workspace = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let shared = std::env::var_os("SPACER_SHARED")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace.join("../shared"))
        .join("textures");
    if shared.is_dir() {
        shared
    } else {
        workspace.join("data/fixtures/textures")
    }
}

fn write_png(path: &std::path::Path, w: u32, h: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 90]));
    img.save(path).expect("write test png");
}

#[test]
fn kinds_come_from_file_names_and_are_downscaled() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_png(&dir.path().join("grass_01.png"), 300, 200);
    write_png(&dir.path().join("grass_02.png"), 64, 64);
    write_png(&dir.path().join("paving_stones_07.png"), 80, 90);
    std::fs::write(dir.path().join("notes.txt"), "not an image").expect("write");
    let bank = TextureBank::from_dir(dir.path(), 100).expect("bank");
    assert_eq!(bank.kinds(), ["grass", "paving_stones"]);
    assert_eq!(bank.textures().len(), 3);
    assert_eq!(bank.textures_of_kind(0).len(), 2);
    let big = &bank.textures()[0];
    assert_eq!(big.name, "grass_01");
    assert_eq!(big.source_size, (300, 200));
    assert_eq!(big.image.dimensions(), (150, 100));
    assert_eq!(big.sha256.len(), 64);
}

#[test]
fn tiny_or_unreadable_images_name_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_png(&dir.path().join("sand_01.png"), 16, 64);
    let err = TextureBank::from_dir(dir.path(), 128).expect_err("tiny image accepted");
    assert!(matches!(err, Error::TextureTooSmall { .. }), "{err}");
    assert!(err.to_string().contains("sand_01.png"), "{err}");

    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("mud_01.jpg"), b"definitely not a jpeg").expect("write");
    let err = TextureBank::from_dir(dir.path(), 128).expect_err("garbage accepted");
    assert!(err.to_string().contains("mud_01.jpg"), "{err}");

    let dir = tempfile::tempdir().expect("tempdir");
    let err = TextureBank::from_dir(dir.path(), 128).expect_err("empty folder accepted");
    assert!(matches!(err, Error::NoTextures { .. }), "{err}");
}

#[test]
fn the_photo_bank_loads_with_the_kinds_of_its_provenance() {
    let root = shared_or_fixture_textures();
    let dir = root.join("train");
    let bank = TextureBank::from_dir(&dir, 256).expect("train textures");
    // Every kind the provenance lists for the training split, and no other.
    let provenance =
        std::fs::read_to_string(root.join("PROVENANCE.tsv")).expect("textures/PROVENANCE.tsv");
    let mut kinds: Vec<&str> = provenance
        .lines()
        .skip(1)
        .filter_map(|row| {
            let cols: Vec<&str> = row.split('\t').collect();
            (cols.first() == Some(&"train")).then(|| cols.get(2).copied().unwrap_or_default())
        })
        .collect();
    kinds.sort_unstable();
    kinds.dedup();
    assert_eq!(bank.kinds(), kinds);
    assert!(bank.kinds().len() >= 4, "kinds {:?}", bank.kinds());
    assert!(bank.kinds().iter().any(|k| k == "paving_stones"));
    for t in bank.textures() {
        assert!(t.image.width().min(t.image.height()) <= 256);
    }
}
