//! Property tests of the diamond-square label maps.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use spacer_synth::{generate_label_map, MaskConfig};

fn cfg(k: usize, roughness: f32) -> MaskConfig {
    MaskConfig {
        k,
        roughness,
        min_region_frac: 0.02,
        max_attempts: 8,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, rng_algorithm: proptest::test_runner::RngAlgorithm::ChaCha, ..ProptestConfig::default() })]

    /// Every pixel has exactly one label in 0..k (disjoint and covering), and every region is
    /// non-empty and above the minimum area.
    #[test]
    fn masks_partition_the_image(seed in any::<u64>(), k in 2usize..=6, w in 16u32..80, h in 16u32..80, r in 0.2f32..0.9) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let c = cfg(k, r);
        let map = generate_label_map(w, h, &c, &mut rng).expect("label map");
        prop_assert_eq!(map.labels().len(), (w * h) as usize);
        prop_assert!(map.labels().iter().all(|&l| (l as usize) < k));
        let areas = map.areas();
        prop_assert_eq!(areas.iter().sum::<usize>(), (w * h) as usize);
        let min_area = (0.02 * (w * h) as f32).ceil() as usize;
        prop_assert!(areas.iter().all(|&a| a >= min_area.max(1)), "areas {:?}", areas);
        // The masks `labels == l` are disjoint and cover: counting each pixel once per mask
        // it belongs to gives exactly one.
        for y in 0..h {
            for x in 0..w {
                let members = (0..k as u8).filter(|&l| map.get(x, y) == l).count();
                prop_assert_eq!(members, 1);
            }
        }
    }

    /// The same seed gives the same bytes.
    #[test]
    fn same_seed_same_masks(seed in any::<u64>(), k in 2usize..=6) {
        let a = generate_label_map(48, 40, &cfg(k, 0.6), &mut ChaCha8Rng::seed_from_u64(seed)).expect("map");
        let b = generate_label_map(48, 40, &cfg(k, 0.6), &mut ChaCha8Rng::seed_from_u64(seed)).expect("map");
        prop_assert_eq!(a.labels(), b.labels());
    }
}

/// Higher roughness gives longer boundaries (summed over seeds, so that one odd draw cannot
/// decide it), at every k.
#[test]
fn rougher_fields_give_more_boundary() {
    for k in [2usize, 4, 6] {
        let total = |r: f32| -> usize {
            (0..24u64)
                .map(|seed| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    generate_label_map(128, 128, &cfg(k, r), &mut rng)
                        .expect("map")
                        .boundary_length()
                })
                .sum()
        };
        let smooth = total(0.35);
        let rough = total(0.8);
        assert!(
            rough as f64 > 1.3 * smooth as f64,
            "k = {k}: boundary {rough} at roughness 0.8 vs {smooth} at 0.35"
        );
    }
}
