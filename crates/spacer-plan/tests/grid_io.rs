//! Cost grid construction, validation and file round trips.

use spacer_plan::{CostGrid, Error, GridEncoding};

fn sample_grid() -> CostGrid {
    let costs = vec![0.0, 0.25, 1.0, f32::INFINITY, 0.5, 0.75, 0.125, 0.9];
    CostGrid::new(4, 2, costs, 0.5).expect("valid grid")
}

#[test]
fn rejects_bad_costs_with_the_cell() {
    let err = CostGrid::new(2, 2, vec![0.0, f32::NAN, 1.0, 1.0], 1.0).expect_err("nan");
    assert!(matches!(err, Error::NanCost { x: 1, y: 0 }), "{err}");
    let err = CostGrid::new(2, 2, vec![0.0, 1.0, -0.5, 1.0], 1.0).expect_err("negative");
    assert!(
        matches!(err, Error::NegativeCost { x: 0, y: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("(0, 1)"));
    let err = CostGrid::new(2, 1, vec![0.0, f32::NEG_INFINITY], 1.0).expect_err("-inf");
    assert!(matches!(err, Error::NegativeCost { .. }));
    assert!(matches!(
        CostGrid::new(0, 3, vec![], 1.0),
        Err(Error::EmptyGrid { .. })
    ));
    assert!(matches!(
        CostGrid::new(2, 2, vec![0.0; 3], 1.0),
        Err(Error::SizeMismatch {
            expected: 4,
            len: 3,
            ..
        })
    ));
    assert!(matches!(
        CostGrid::new(1, 1, vec![0.0], 0.0),
        Err(Error::InvalidCellSize { .. })
    ));
}

#[test]
fn infinity_and_mask_mark_impassable() {
    let grid = sample_grid();
    assert!(grid.is_impassable(3, 0));
    assert!(!grid.is_impassable(0, 0));
    let grid = grid
        .with_impassable(&[false, true, false, false, false, false, false, false])
        .expect("mask of the right size");
    assert!(grid.is_impassable(1, 0));
    assert_eq!(grid.cost(1, 0), Some(f32::INFINITY));
    assert_eq!(grid.min_passable_cost(), Some(0.0));
    assert_eq!(grid.max_passable_cost(), Some(1.0));
}

#[test]
fn npy_and_json_round_trip_exactly() {
    let dir = tempfile::tempdir().expect("temp dir");
    let grid = sample_grid();
    let npy = dir.path().join("g.npy");
    grid.save_npy(&npy).expect("save npy");
    let back = CostGrid::load(&npy).expect("load npy");
    assert_eq!(back.costs(), grid.costs());
    assert_eq!(back.cell_size_m(), 1.0);
    let json = dir.path().join("h.json");
    grid.save_json(&json, GridEncoding::NpyF32)
        .expect("save json");
    assert!(dir.path().join("h.npy").exists());
    let back = CostGrid::load(&json).expect("load json");
    assert_eq!(back, grid);
}

#[test]
fn png16_round_trips_within_quantisation() {
    let dir = tempfile::tempdir().expect("temp dir");
    let grid = sample_grid();
    let json = dir.path().join("p.json");
    grid.save_json(&json, GridEncoding::Png16)
        .expect("save png header");
    let back = CostGrid::load(&json).expect("load png header");
    assert_eq!(back.impassable(), grid.impassable());
    assert_eq!(back.cell_size_m(), 0.5);
    for (a, b) in back.costs().iter().zip(grid.costs()) {
        if b.is_finite() {
            assert!((a - b).abs() <= 0.9 / 65534.0, "{a} vs {b}");
        }
    }
    // A bare PNG holds [0, 1] and no impassable cells.
    let bare = dir.path().join("bare.png");
    let err = grid.save_png16(&bare).expect_err("inf cell");
    assert!(err.to_string().contains("JSON header"), "{err}");
    let ok = CostGrid::new(2, 1, vec![0.2, 1.0], 1.0).expect("grid");
    ok.save_png16(&bare).expect("save bare png");
    let back = CostGrid::load(&bare).expect("load bare png");
    assert!((back.costs()[0] - 0.2).abs() < 1e-5);
    assert_eq!(back.costs()[1], 1.0);
}

#[test]
fn loads_numpy_written_files_and_rejects_garbage() {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/skimage");
    let grid = CostGrid::load(&data.join("map0.npy")).expect("numpy-written npy");
    assert_eq!((grid.width(), grid.height()), (12, 9));
    assert!(grid.impassable().iter().any(|&b| b));
    let dir = tempfile::tempdir().expect("temp dir");
    let bad = dir.path().join("bad.npy");
    std::fs::write(&bad, b"hello").expect("write");
    let err = CostGrid::load(&bad).expect_err("garbage");
    assert!(matches!(err, Error::Format { .. }), "{err}");
    let err = CostGrid::load(&dir.path().join("x.tiff")).expect_err("extension");
    assert!(err.to_string().contains(".npy"), "{err}");
    let err = CostGrid::load(&dir.path().join("missing.npy")).expect_err("missing");
    assert!(matches!(err, Error::Io { .. }));
}
