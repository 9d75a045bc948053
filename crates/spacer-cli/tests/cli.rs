//! The `spacer` binary on the shipped example, and its errors on bad input.

use std::process::Command;

use crate::support::{example_dir, vae_dir};

fn spacer() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_spacer"));
    cmd.env("SPACER_VAE_DIR", vae_dir());
    cmd
}

#[test]
fn costmap_and_plan_on_the_example() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path();
    let image = example_dir().join("terrain.png");
    let prefs = example_dir().join("prefs.json");
    let status = spacer()
        .args(["costmap", "--method", "nearest-patch", "--image"])
        .arg(&image)
        .arg("--prefs")
        .arg(&prefs)
        .arg("--out")
        .arg(out.join("c.png"))
        .arg("--out")
        .arg(out.join("c.pgm"))
        .arg("--out")
        .arg(out.join("c.npy"))
        .output()
        .expect("run spacer");
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    for f in ["c.png", "c.pgm", "c.yaml", "c.npy"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }

    let run = spacer()
        .args([
            "plan",
            "--method",
            "nearest-patch",
            "--start",
            "20,230",
            "--goal",
            "235,30",
            "--image",
        ])
        .arg(&image)
        .arg("--prefs")
        .arg(&prefs)
        .arg("--out")
        .arg(out.join("path.json"))
        .arg("--render")
        .arg(out.join("overlay.png"))
        .output()
        .expect("run spacer");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let path: spacer_cli::PathFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("path.json")).expect("path.json"))
            .expect("path JSON");
    assert_eq!(path.start_px, [20, 230]);
    assert_eq!(path.waypoints_px.len(), path.waypoints_m.len());
    assert!(path.length_m > 20.0);
    let overlay = image::open(out.join("overlay.png")).expect("overlay");
    assert_eq!((overlay.width(), overlay.height()), (256, 256));
}

#[test]
fn bad_input_gives_a_message_not_a_panic() {
    let dir = tempfile::tempdir().expect("tempdir");
    let garbage = dir.path().join("garbage.png");
    std::fs::write(&garbage, b"not a png").expect("write");
    let cases: Vec<Vec<std::ffi::OsString>> = vec![
        vec![
            "costmap".into(),
            "--method".into(),
            "nearest-patch".into(),
            "--image".into(),
            garbage.clone().into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "nearest-patch".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            garbage.clone().into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "plan".into(),
            "--method".into(),
            "nearest-patch".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--start".into(),
            "900,1".into(),
            "--goal".into(),
            "1,1".into(),
            "--out".into(),
            dir.path().join("p.json").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "nearest-patch".into(),
            "--refine".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "spacer-paper".into(),
            "--refine".into(),
            "--refine-detail".into(),
            "2".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "spacer-paper".into(),
            "--refine".into(),
            "--refine-sharpen".into(),
            "0".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "spacer-paper".into(),
            "--refine".into(),
            "--refine-colour".into(),
            "0".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--method".into(),
            "spacer-paper".into(),
            "--checkpoint".into(),
            dir.path().join("no-such-checkpoint").into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--anchor".into(),
            dir.path().join("no-such-anchor").into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
        vec![
            "costmap".into(),
            "--refine".into(),
            "--image".into(),
            example_dir().join("terrain.png").into(),
            "--prefs".into(),
            example_dir().join("prefs.json").into(),
            "--out".into(),
            dir.path().join("c.png").into(),
        ],
    ];
    for args in cases {
        let out = spacer().args(&args).output().expect("run spacer");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(stderr.contains("Error"), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}

/// An error is printed with each of its causes once: a preference file whose pair names one
/// patch twice says where, what is wrong and how it is wrong, each line a single time, and the
/// exit status is a failure.
#[test]
fn an_error_and_its_causes_are_each_printed_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let prefs = dir.path().join("same.json");
    let patch = r#"{"kind": "rect", "x": 8, "y": 8, "width": 16, "height": 16}"#;
    std::fs::write(
        &prefs,
        format!(
            r#"{{"version": 1, "pairs": [{{"preferred": {patch}, "other": {patch}, "strength": 0.5}}]}}"#
        ),
    )
    .expect("write prefs");
    let out = spacer()
        .env("RUST_BACKTRACE", "0")
        .args(["costmap", "--method", "nearest-patch", "--image"])
        .arg(example_dir().join("terrain.png"))
        .arg("--prefs")
        .arg(&prefs)
        .arg("--out")
        .arg(dir.path().join("c.png"))
        .output()
        .expect("run spacer");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.starts_with("Error: loading "), "{stderr}");
    assert!(stderr.contains("same.json"), "{stderr}");
    let problem = "is the same patch as `preferred`";
    assert_eq!(stderr.matches(problem).count(), 1, "{stderr}");
    assert_eq!(stderr.matches("Caused by:").count(), 1, "{stderr}");
    assert!(!dir.path().join("c.png").exists());
}

/// The shipped context-anchored checkpoint is the default method and gives a costmap of the
/// image's size; the paper's network and its refinement stay reachable by `--method`.
#[test]
fn spacer_checkpoint_is_the_default_method() {
    for shipped in ["spacer-anchored", "spacer-default"] {
        let checkpoint = crate::support::workspace_root()
            .join("data/checkpoints")
            .join(shipped);
        assert!(
            checkpoint.is_dir(),
            "the shipped checkpoint is missing: {}",
            checkpoint.display()
        );
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // `spacer costmap` on the example with `extra` flags, written to `name`; its stderr.
    let costmap = |extra: &[&str], name: &str| -> String {
        let out = spacer()
            .current_dir(crate::support::workspace_root())
            .arg("costmap")
            .args(extra)
            .arg("--image")
            .arg(example_dir().join("terrain.png"))
            .arg("--prefs")
            .arg(example_dir().join("prefs.json"))
            .arg("--out")
            .arg(dir.path().join(name))
            .output()
            .expect("run spacer");
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{extra:?}: {stderr}");
        stderr
    };
    let stderr = costmap(&[], "a.npy");
    assert!(
        stderr.contains("costmaps by SPACER (context-anchored)"),
        "{stderr}"
    );
    let anchored = spacer_plan::CostGrid::load_npy(&dir.path().join("a.npy")).expect("npy");
    assert_eq!((anchored.width(), anchored.height()), (256, 256));
    // The costmap a planner is given: softer, and what `spacer plan` plans on and writes.
    costmap(&["--for-planning"], "p.npy");
    let planning = spacer_plan::CostGrid::load_npy(&dir.path().join("p.npy")).expect("npy");
    assert_eq!((planning.width(), planning.height()), (256, 256));
    assert_ne!(
        anchored.costs(),
        planning.costs(),
        "the planner's costmap is its own"
    );
    let manifest = crate::support::example_manifest();
    let point = |v: &serde_json::Value| format!("{},{}", v[0], v[1]);
    let out = spacer()
        .current_dir(crate::support::workspace_root())
        .arg("plan")
        .arg("--image")
        .arg(example_dir().join("terrain.png"))
        .arg("--prefs")
        .arg(example_dir().join("prefs.json"))
        .args(["--start", &point(&manifest["start"])])
        .args(["--goal", &point(&manifest["goal"])])
        .arg("--out")
        .arg(dir.path().join("path.json"))
        .arg("--costmap-out")
        .arg(dir.path().join("planned.npy"))
        .output()
        .expect("run spacer plan");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let planned = spacer_plan::CostGrid::load_npy(&dir.path().join("planned.npy")).expect("npy");
    assert_eq!(
        planned.costs(),
        planning.costs(),
        "plan writes what it planned on"
    );
    let stderr = costmap(&["--method", "spacer-paper"], "c.npy");
    assert!(
        stderr.contains("costmaps by the paper's network"),
        "{stderr}"
    );
    let grid = spacer_plan::CostGrid::load_npy(&dir.path().join("c.npy")).expect("npy");
    assert_eq!((grid.width(), grid.height()), (256, 256));
    assert_ne!(anchored.costs(), grid.costs(), "two methods, two costmaps");

    // With the context refinement: the same size, different costs.
    costmap(
        &[
            "--method",
            "spacer-paper",
            "--refine",
            "--refine-preset",
            "levels",
        ],
        "r.npy",
    );
    // The refined costs may leave [0, 1] (the planner clamps them), which spacer-plan's reader
    // rejects; read the float32 payload, which is the file's tail.
    let payload = |name: &str| -> Vec<f32> {
        let bytes = std::fs::read(dir.path().join(name)).expect("read the .npy");
        assert!(
            bytes.len() > 256 * 256 * 4,
            "{name} has {} bytes",
            bytes.len()
        );
        bytes[bytes.len() - 256 * 256 * 4..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let refined = payload("r.npy");
    assert!(refined.iter().all(|c| c.is_finite()));
    let changed = grid
        .costs()
        .iter()
        .zip(&refined)
        .filter(|(a, b)| (*a - *b).abs() > 1e-4)
        .count();
    assert!(changed > 0, "the refinement changed no cost");

    // Detail 0 paints each terrain with its level: the decoder's stray pixels go, so the
    // costmap's range shrinks.
    costmap(
        &[
            "--method",
            "spacer-paper",
            "--refine",
            "--refine-preset",
            "levels",
            "--refine-detail",
            "0",
        ],
        "f.npy",
    );
    let flat = payload("f.npy");
    let range = |v: &[f32]| {
        let (lo, hi) = v
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &c| (l.min(c), h.max(c)));
        hi - lo
    };
    assert!(
        range(&flat) < range(&refined),
        "detail 0 range {} vs detail 1 range {}",
        range(&flat),
        range(&refined)
    );

    // The pixel-level assignment (from the network's pixel edges) and the colour guide (from
    // the image's) move the painted borders off the 8-pixel latent grid: some costs change,
    // all stay finite.
    for (flag, value, name) in [
        ("--refine-sharpen", "0.5", "s.npy"),
        ("--refine-colour", "0.05", "g.npy"),
    ] {
        costmap(
            &[
                "--method",
                "spacer-paper",
                "--refine",
                "--refine-preset",
                "levels",
                "--refine-detail",
                "0",
                flag,
                value,
            ],
            name,
        );
        let moved_off_the_grid = payload(name);
        assert!(moved_off_the_grid.iter().all(|c| c.is_finite()), "{flag}");
        let moved = flat
            .iter()
            .zip(&moved_off_the_grid)
            .filter(|(a, b)| (*a - *b).abs() > 1e-4)
            .count();
        assert!(moved > 0, "{flag} {value} changed no cost");
    }

    // `--refine` alone is the recommended preset: detail 0 with the colour guide.
    costmap(&["--method", "spacer-paper", "--refine"], "d.npy");
    assert_eq!(payload("d.npy"), payload("g.npy"));
}

/// `spacer costmap` on the example from `cwd` with no `SPACER_VAE_DIR`, no cache and no
/// download, with `extra` flags; its output.
fn costmap_offline(cwd: &std::path::Path, extra: &[&std::ffi::OsStr]) -> std::process::Output {
    let image = example_dir().join("terrain.png");
    let prefs = example_dir().join("prefs.json");
    Command::new(env!("CARGO_BIN_EXE_spacer"))
        .current_dir(cwd)
        .env_remove("SPACER_VAE_DIR")
        .env_remove("XDG_CACHE_HOME")
        .env("HOME", cwd)
        .env("SPACER_NO_DOWNLOAD", "1")
        .args(["costmap", "--method", "nearest-patch", "--image"])
        .arg(&image)
        .arg("--prefs")
        .arg(&prefs)
        .arg("--out")
        .arg(cwd.join("c.png"))
        .args(extra)
        .output()
        .expect("run spacer")
}

/// Outside any clone, with nothing configured, the binary finds the weights of the workspace
/// it was built in.
#[test]
fn the_binary_finds_the_repository_weights_with_nothing_configured() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = costmap_offline(dir.path(), &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.path().join("c.png").is_file());
}

/// Missing or corrupt autoencoder weights read as such, never as a bad SPACER checkpoint.
#[test]
fn a_weights_failure_reads_as_a_weights_failure() {
    let dir = tempfile::tempdir().expect("tempdir");
    let weights = dir.path().join("weights");
    std::fs::create_dir_all(&weights).expect("mkdir");
    let flag = [std::ffi::OsStr::new("--vae-dir"), weights.as_os_str()];
    let stderr = |out: std::process::Output| {
        assert!(!out.status.success(), "should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let missing = stderr(costmap_offline(dir.path(), &flag));
    assert!(
        missing.contains("autoencoder weights are missing"),
        "{missing}"
    );
    assert!(missing.contains("taef2_encoder.pth"), "{missing}");
    assert!(!missing.contains("checkpoint"), "{missing}");
    for name in ["taef2_encoder.pth", "taef2_decoder.pth"] {
        std::fs::copy(vae_dir().join(name), weights.join(name)).expect("copy weights");
    }
    let bytes = std::fs::read(weights.join("taef2_decoder.pth")).expect("read");
    std::fs::write(weights.join("taef2_decoder.pth"), &bytes[..100]).expect("truncate");
    let corrupt = stderr(costmap_offline(dir.path(), &flag));
    assert!(corrupt.contains("truncated or corrupt"), "{corrupt}");
    assert!(
        corrupt.contains("0a44a31e1ae59eb9dbf9359d24942fd3ef5928162c1800d97a28c61d51be0ab5"),
        "{corrupt}"
    );
    assert!(!corrupt.contains("checkpoint"), "{corrupt}");
}

fn stderr_of(output: &std::process::Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Runs `spacer` with `args` on the example's image and prefs (unless `args` names its own).
fn run_on_example(args: &[&std::ffi::OsStr]) -> std::process::Output {
    spacer().args(args).output().expect("run spacer")
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

/// Failure 6 on the command line: a truncated JPEG is an error, not a grey-padded image.
#[test]
fn a_truncated_jpeg_is_an_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = image::open(example_dir().join("terrain.png"))
        .expect("terrain")
        .into_rgb8();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode_image(&image)
        .expect("encode");
    let half = dir.path().join("half.jpg");
    std::fs::write(&half, &jpeg[..jpeg.len() / 2]).expect("write");
    let prefs = example_dir().join("prefs.json");
    let out = dir.path().join("c.png");
    let output = run_on_example(&[
        os("costmap"),
        os("--method"),
        os("nearest-patch"),
        os("--image"),
        half.as_os_str(),
        os("--prefs"),
        prefs.as_os_str(),
        os("--out"),
        out.as_os_str(),
    ]);
    assert!(!output.status.success());
    assert!(
        stderr_of(&output).contains("damaged JPEG"),
        "{}",
        stderr_of(&output)
    );
    assert!(!out.exists());
}

/// Inputs are read with size limits, and every argument is checked before any model loads
/// (a missing autoencoder folder would otherwise be the error).
#[test]
fn arguments_are_checked_before_any_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = example_dir().join("terrain.png");
    let prefs = example_dir().join("prefs.json");
    let no_vae = dir.path().join("no-such-vae");
    let base = |extra: &[&std::ffi::OsStr], image: &std::path::Path, prefs: &std::path::Path| {
        let mut args = vec![
            os("costmap"),
            os("--method"),
            os("nearest-patch"),
            os("--vae-dir"),
        ];
        args.push(no_vae.as_os_str());
        args.extend([
            os("--image"),
            image.as_os_str(),
            os("--prefs"),
            prefs.as_os_str(),
        ]);
        args.extend_from_slice(extra);
        run_on_example(&args)
    };
    let good_out = dir.path().join("c.png");
    let tiff = dir.path().join("c.tiff");
    let output = base(
        &[
            os("--out"),
            good_out.as_os_str(),
            os("--out"),
            tiff.as_os_str(),
        ],
        &image,
        &prefs,
    );
    assert!(!output.status.success());
    assert!(
        stderr_of(&output).contains("--out"),
        "{}",
        stderr_of(&output)
    );
    let output = base(
        &[os("--out"), good_out.as_os_str(), os("--headings"), os("2")],
        &image,
        &prefs,
    );
    assert!(
        stderr_of(&output).contains("headings"),
        "{}",
        stderr_of(&output)
    );
    let output = base(
        &[
            os("--out"),
            good_out.as_os_str(),
            os("--render"),
            tiff.as_os_str(),
        ],
        &image,
        &prefs,
    );
    assert!(
        stderr_of(&output).contains("--render"),
        "{}",
        stderr_of(&output)
    );
    let zero = std::path::Path::new("/dev/zero");
    let output = base(&[os("--out"), good_out.as_os_str()], &image, zero);
    assert!(
        stderr_of(&output).contains("limit"),
        "{}",
        stderr_of(&output)
    );
    let output = base(&[os("--out"), good_out.as_os_str()], zero, &prefs);
    assert!(
        stderr_of(&output).contains("limit"),
        "{}",
        stderr_of(&output)
    );
    assert!(!good_out.exists());
    // A checkpoint folder named explicitly must exist.
    let output = spacer()
        .env("SPACER_CHECKPOINT", dir.path().join("mistyped"))
        .args(["costmap", "--method", "spacer-paper", "--image"])
        .arg(&image)
        .arg("--prefs")
        .arg(&prefs)
        .arg("--out")
        .arg(&good_out)
        .output()
        .expect("run spacer");
    assert!(!output.status.success());
    let err = stderr_of(&output);
    assert!(
        err.contains("SPACER_CHECKPOINT") && err.contains("does not exist"),
        "{err}"
    );
}

/// Several outputs are written all or nothing, and a path from start to start has length 0.
#[test]
fn outputs_all_or_nothing_and_a_zero_length_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = example_dir().join("terrain.png");
    let prefs = example_dir().join("prefs.json");
    let blocker = dir.path().join("blocker");
    std::fs::write(&blocker, b"a file, not a folder").expect("write");
    let first = dir.path().join("first.png");
    let second = blocker.join("second.pgm");
    let output = run_on_example(&[
        os("costmap"),
        os("--method"),
        os("nearest-patch"),
        os("--image"),
        image.as_os_str(),
        os("--prefs"),
        prefs.as_os_str(),
        os("--out"),
        first.as_os_str(),
        os("--out"),
        second.as_os_str(),
    ]);
    assert!(!output.status.success(), "{}", stderr_of(&output));
    assert!(
        !first.exists(),
        "the first output was written although the second failed"
    );
    let path_json = dir.path().join("path.json");
    let output = run_on_example(&[
        os("plan"),
        os("--method"),
        os("nearest-patch"),
        os("--image"),
        image.as_os_str(),
        os("--prefs"),
        prefs.as_os_str(),
        os("--start"),
        os("40,40"),
        os("--goal"),
        os("40,40"),
        os("--out"),
        path_json.as_os_str(),
    ]);
    assert!(output.status.success(), "{}", stderr_of(&output));
    let text = std::fs::read_to_string(&path_json).expect("path.json");
    assert!(text.contains("\"length_m\": 0.0"), "{text}");
    assert!(!text.contains("-0.0"), "{text}");
}
