//! Export files, written to disk and read back as a robot stack would read them.

use spacer_cli::{write_costmap, ExportConfig, NAV2_INSCRIBED, NAV2_LETHAL, NAV2_UNKNOWN};
use spacer_model::Costmap;

fn ramp() -> Costmap {
    // 4 x 3: costs 0, 0.1, ..., 1.1 (the last clamps to 1), one unknown cell.
    let mut costs: Vec<f32> = (0..12).map(|i| i as f32 / 10.0).collect();
    costs[5] = f32::NAN;
    Costmap::new(4, 3, costs).expect("raster")
}

fn parse_pgm(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
    let text_end = bytes
        .iter()
        .enumerate()
        .filter(|(_, &b)| b == b'\n')
        .nth(2)
        .map(|(i, _)| i + 1)
        .expect("three header lines");
    let header = std::str::from_utf8(&bytes[..text_end]).expect("ascii header");
    let fields: Vec<&str> = header.split_whitespace().collect();
    assert_eq!(fields[0], "P5");
    assert_eq!(fields[3], "255");
    let (w, h) = (fields[1].parse().expect("w"), fields[2].parse().expect("h"));
    (w, h, bytes[text_end..].to_vec())
}

#[test]
fn map_server_pgm_and_yaml() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("site.pgm");
    let cfg = ExportConfig {
        resolution_m: 0.25,
        origin: [-3.0, 2.5, 0.1],
        lethal_cost: Some(0.95),
        ..ExportConfig::default()
    };
    let written = write_costmap(&path, &ramp(), &cfg).expect("write");
    assert_eq!(written, vec![path.clone(), dir.path().join("site.yaml")]);
    let (w, h, pixels) = parse_pgm(&std::fs::read(&path).expect("pgm"));
    assert_eq!((w, h, pixels.len()), (4, 3, 12));
    // map_server scale mode with negate 0: occupancy = round((1 - pixel/255) * 100) within the
    // thresholds 0 and 1 gives back 100 * cost.
    let occupancy: Vec<i32> = pixels
        .iter()
        .map(|&p| ((1.0 - f64::from(p) / 255.0) * 100.0).round() as i32)
        .collect();
    assert_eq!(
        occupancy,
        vec![0, 10, 20, 30, 40, 100, 60, 70, 80, 90, 100, 100]
    );
    let yaml = std::fs::read_to_string(dir.path().join("site.yaml")).expect("yaml");
    for line in [
        "image: site.pgm",
        "mode: scale",
        "resolution: 0.25",
        "origin: [-3, 2.5, 0.1]",
        "negate: 0",
        "occupied_thresh: 1.0",
        "free_thresh: 0.0",
    ] {
        assert!(
            yaml.lines().any(|l| l == line),
            "missing {line:?} in\n{yaml}"
        );
    }
}

#[test]
fn nav2_values_in_pgm_png_and_npy() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = ExportConfig {
        nav2: true,
        lethal_cost: Some(1.0),
        inscribed_radius_m: 0.1,
        resolution_m: 0.1,
        ..ExportConfig::default()
    };
    let pgm = dir.path().join("nav2.pgm");
    let written = write_costmap(&pgm, &ramp(), &cfg).expect("write");
    assert_eq!(written.len(), 1, "no map_server YAML for raw Nav2 values");
    let (_, _, values) = parse_pgm(&std::fs::read(&pgm).expect("pgm"));
    // Cells 10 and 11 are lethal (cost >= 1); cells 6, 7 (above) and 9 (left) are within 1 cell.
    assert_eq!(values[10], NAV2_LETHAL);
    assert_eq!(values[11], NAV2_LETHAL);
    assert_eq!(values[5], NAV2_UNKNOWN);
    for i in [6, 7, 9] {
        assert_eq!(values[i], NAV2_INSCRIBED, "cell {i}");
    }
    assert_eq!(&values[..5], &[0, 25, 50, 76, 101]);

    let png = dir.path().join("nav2.png");
    write_costmap(&png, &ramp(), &cfg).expect("write png");
    let img = image::open(&png).expect("decode").into_luma8();
    assert_eq!(img.as_raw(), &values);

    let npy = dir.path().join("nav2.npy");
    write_costmap(&npy, &ramp(), &cfg).expect("write npy");
    let bytes = std::fs::read(&npy).expect("npy");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).expect("header");
    assert!(
        header.contains("'descr': '|u1'") && header.contains("'shape': (3, 4)"),
        "{header}"
    );
    assert_eq!(&bytes[10 + header_len..], &values[..]);
}

#[test]
fn png16_and_float_npy() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raster = Costmap::new(3, 2, vec![0.0, 0.25, 0.5, 0.75, 1.0, 0.125]).expect("raster");
    let png = dir.path().join("c.png");
    write_costmap(&png, &raster, &ExportConfig::default()).expect("png");
    let img = image::open(&png).expect("decode").into_luma16();
    assert_eq!(img.as_raw(), &vec![0, 16384, 32768, 49151, 65535, 8192]);

    let npy = dir.path().join("c.npy");
    write_costmap(&npy, &raster, &ExportConfig::default()).expect("npy");
    // spacer-plan reads it back as the same grid.
    let grid = spacer_plan::CostGrid::load_npy(&npy).expect("spacer-plan reads the npy");
    assert_eq!((grid.width(), grid.height()), (3, 2));
    assert_eq!(grid.costs(), raster.costs());
}

#[test]
fn bad_export_settings_are_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bad = ExportConfig {
        resolution_m: 0.0,
        ..ExportConfig::default()
    };
    let err = write_costmap(&dir.path().join("x.pgm"), &ramp(), &bad).expect_err("resolution 0");
    assert!(err.to_string().contains("--resolution"), "{err}");
    let err = write_costmap(&dir.path().join("x.bmp"), &ramp(), &ExportConfig::default())
        .expect_err("bmp");
    assert!(err.to_string().contains(".pgm"), "{err}");
    assert!(!dir.path().join("x.pgm").exists());
}
