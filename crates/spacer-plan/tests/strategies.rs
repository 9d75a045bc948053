//! Random costmaps and queries for the property tests.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spacer_plan::CostGrid;

/// A random map with a passable start and goal.
#[derive(Debug, Clone)]
pub(crate) struct Scenario {
    pub(crate) grid: CostGrid,
    pub(crate) start: (usize, usize),
    pub(crate) goal: (usize, usize),
}

/// A `width x height` map with costs uniform in `[0.05, 1]`, a `blocked` fraction of cells
/// impassable, and a random passable start and goal.
pub(crate) fn scenario(width: usize, height: usize, blocked: f64, seed: u64) -> Scenario {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut costs: Vec<f32> = (0..width * height)
        .map(|_| {
            if rng.gen::<f64>() < blocked {
                f32::INFINITY
            } else {
                rng.gen_range(0.05f32..1.0)
            }
        })
        .collect();
    let mut pick = |costs: &mut Vec<f32>| {
        let i = rng.gen_range(0..width * height);
        if !costs[i].is_finite() {
            costs[i] = 0.5;
        }
        (i % width, i / width)
    };
    let start = pick(&mut costs);
    let goal = pick(&mut costs);
    let cell_size_m = 0.25 + f64::from(u8::try_from(seed % 4).unwrap_or(0));
    let grid = CostGrid::new(width, height, costs, cell_size_m).expect("valid random grid");
    Scenario { grid, start, goal }
}

/// Scenarios of 6 to 30 cells a side with up to 30 % impassable cells.
pub(crate) fn scenarios() -> impl Strategy<Value = Scenario> {
    (6usize..30, 6usize..30, 0.0f64..0.3, any::<u64>())
        .prop_map(|(w, h, blocked, seed)| scenario(w, h, blocked, seed))
}

/// A deterministic proptest configuration (fixed seed, no failure files).
pub(crate) fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5BACE5),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// `.npy`-like files: the magic, any version byte, a header dict built from plausible and
/// hostile pieces (shapes up to `u64::MAX`, wrong dtypes, junk), a declared header length that
/// may disagree with the real one, then a short body; or bytes that are anything at all.
pub(crate) fn npy_like_bytes() -> impl Strategy<Value = Vec<u8>> {
    let descr = prop_oneof![
        Just("'<f4'".to_owned()),
        Just("'>f8'".to_owned()),
        Just("'<i4'".to_owned()),
        "[ -~]{0,8}",
    ];
    let fortran = prop_oneof![
        Just("True".to_owned()),
        Just("False".to_owned()),
        "[ -~]{0,6}"
    ];
    let shape =
        prop::collection::vec(any::<u64>().prop_map(|v| v >> (v % 64)), 0..4).prop_map(|dims| {
            let inner: Vec<String> = dims.iter().map(u64::to_string).collect();
            format!("({})", inner.join(", "))
        });
    let structured = (
        any::<u8>(),
        descr,
        fortran,
        shape,
        any::<i8>(),
        prop::collection::vec(any::<u8>(), 0..64),
    )
        .prop_map(|(version, descr, fortran, shape, len_error, body)| {
            let dict =
                format!("{{'descr': {descr}, 'fortran_order': {fortran}, 'shape': {shape}, }}\n");
            let mut bytes = b"\x93NUMPY".to_vec();
            bytes.extend_from_slice(&[version % 4, 0]);
            let len = (dict.len() as i64 + i64::from(len_error)).clamp(0, 65535) as u16;
            bytes.extend_from_slice(&len.to_le_bytes());
            if version % 4 >= 2 {
                bytes.extend_from_slice(&[0, 0]);
            }
            bytes.extend_from_slice(dict.as_bytes());
            bytes.extend_from_slice(&body);
            bytes
        });
    prop_oneof![
        3 => structured,
        1 => prop::collection::vec(any::<u8>(), 0..256),
    ]
}

/// JSON grid headers: plausible keys with values of any JSON type, or arbitrary text.
pub(crate) fn grid_header_like_text() -> impl Strategy<Value = String> {
    let value = prop_oneof![
        Just("null".to_owned()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        "\"[ -~]{0,12}\"".prop_map(|s| s),
        Just("\"grid.npy\"".to_owned()),
        Just("[1, 2]".to_owned()),
    ];
    let keys = prop::sample::subsequence(
        vec![
            "version",
            "width",
            "height",
            "cell_size_m",
            "data",
            "encoding",
            "min_cost",
            "max_cost",
        ],
        0..8,
    );
    let structured = (keys, prop::collection::vec(value, 8)).prop_map(|(keys, values)| {
        let fields: Vec<String> = keys
            .iter()
            .zip(values)
            .map(|(k, v)| format!("\"{k}\": {v}"))
            .collect();
        format!("{{{}}}", fields.join(", "))
    });
    prop_oneof![3 => structured, 1 => "[ -~]{0,64}"]
}
