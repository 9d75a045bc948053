//! The shipped example is exactly what `spacer make-example` makes.

use crate::support::example_dir;

#[test]
fn shipped_example_is_reproducible() {
    let dir = tempfile::tempdir().expect("tempdir");
    spacer_cli::write_example(dir.path(), &spacer_cli::ExampleConfig::default())
        .expect("write example");
    let shipped = image::open(example_dir().join("terrain.png"))
        .expect("shipped image")
        .into_rgb8();
    let made = image::open(dir.path().join("terrain.png"))
        .expect("made image")
        .into_rgb8();
    assert_eq!(shipped.dimensions(), made.dimensions());
    assert!(
        shipped.as_raw() == made.as_raw(),
        "data/examples/demo/terrain.png differs from `spacer make-example`; regenerate it"
    );
    for name in ["prefs.json", "example.json"] {
        let a = std::fs::read_to_string(example_dir().join(name)).expect("shipped");
        let b = std::fs::read_to_string(dir.path().join(name)).expect("made");
        assert_eq!(a, b, "{name} differs from `spacer make-example`");
    }
}

#[test]
fn example_context_matches_its_terrains() {
    let example = spacer_cli::build_example(&spacer_cli::ExampleConfig::default());
    let (w, _) = example.image.dimensions();
    let label_at = |x: u32, y: u32| example.labels[(y * w + x) as usize];
    for pair in example.context.iter() {
        for patch in [&pair.preferred, &pair.other] {
            let spacer_prefs::Patch::Rect {
                x,
                y,
                width,
                height,
            } = *patch
            else {
                panic!("the example uses rectangles");
            };
            let centre = label_at(x + width / 2, y + height / 2);
            let same = (y..y + height)
                .flat_map(|yy| (x..x + width).map(move |xx| (xx, yy)))
                .filter(|&(xx, yy)| label_at(xx, yy) == centre)
                .count();
            assert!(
                same * 10 >= (width * height) as usize * 9,
                "patch {patch:?} mixes terrains"
            );
        }
    }
}
