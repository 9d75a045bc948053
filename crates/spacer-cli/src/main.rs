//! The `spacer` command line: costmaps, planned paths, robot-stack exports, strength
//! elicitation and the click-to-prefer web UI. See `docs/CLI.md`.

use std::io::{BufRead, Write};
use std::net::IpAddr;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use spacer_cli::{
    build_engine, check_outputs, costmap_files, load_context, load_image, overlay_of,
    path_json_bytes, plan_on_image, plan_on_prepared_image, png_bytes_rgb, start_server,
    write_all_atomic, write_atomic, write_costmaps, write_example, ElicitConfig, Elicitation,
    Engine, EngineOptions, ExampleConfig, ExportConfig, LatticePlanner, MethodChoice, PlanRequest,
    Progress, ServeConfig,
};
use spacer_prefs::PreferenceContext;

#[derive(Parser)]
#[command(
    name = "spacer",
    version,
    about = "SPACER: costmaps from an overhead image and scaled terrain preferences"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    precision: spacer_cli::PrecisionFlag,
}

#[derive(Subcommand)]
enum Command {
    /// Compute a costmap and write it (.png 16-bit, .npy float32, .pgm + .yaml for ROS map_server).
    Costmap(CostmapArgs),
    /// Compute a costmap, plan a path from --start to --goal, write the path JSON and an overlay.
    Plan(PlanArgs),
    /// Serve the click-to-prefer web page.
    Serve(ServeArgs),
    /// Find strengths without numbers: pick the best of a few proposed paths, round by round.
    Elicit(ElicitArgs),
    /// Write the procedural demo example (image, context, manifest) into a folder.
    MakeExample(MakeExampleArgs),
    /// Run the shipped example: costmap, path, overlay and path JSON (what `cargo xtask demo` does).
    Demo(DemoArgs),
}

#[derive(Args)]
struct DemoArgs {
    #[command(flatten)]
    engine: EngineArgs,
    /// The example manifest (default: data/examples/demo/example.json of this workspace).
    #[arg(long)]
    example: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "data/runs/demo")]
    out: PathBuf,
}

#[derive(Args, Clone)]
struct EngineArgs {
    /// Costmap method (default: spacer, the context-anchored costmap).
    #[arg(long, value_enum)]
    method: Option<MethodChoice>,
    /// Checkpoint folder of the paper's network, for --method spacer-paper (default:
    /// $SPACER_CHECKPOINT, then data/checkpoints/spacer-default).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Checkpoint folder of the context-anchored costmap (default: $SPACER_ANCHOR, then
    /// data/checkpoints/spacer-anchored).
    #[arg(long)]
    anchor: Option<PathBuf>,
    /// Folder with the frozen autoencoder weights (default: $SPACER_VAE_DIR, the repository's data/models/taef2, the cache, a download).
    #[arg(long)]
    vae_dir: Option<PathBuf>,
    /// Headings of the lattice planner.
    #[arg(long, default_value_t = 40)]
    headings: usize,
    /// Extra planning cost per metre (so the shorter of two equally cheap paths wins).
    #[arg(long, default_value_t = spacer_cli::DEFAULT_COST_PER_M)]
    cost_per_m: f64,
    #[command(flatten)]
    refine: spacer_cli::RefineFlags,
}

impl EngineArgs {
    fn planner(&self) -> LatticePlanner {
        let mut planner = LatticePlanner::default();
        planner.cfg.n_headings = self.headings;
        planner.cfg.cost_per_m = self.cost_per_m;
        planner
    }

    /// Checks the planner's flags, so that a bad one fails before any model loads.
    fn check(&self) -> anyhow::Result<()> {
        self.planner().check()?;
        Ok(())
    }

    fn engine(&self) -> anyhow::Result<Engine> {
        let planner = self.planner();
        let (engine, notices) = build_engine(&EngineOptions {
            method: self.method,
            checkpoint: self.checkpoint.clone(),
            anchor: self.anchor.clone(),
            vae_dir: self.vae_dir.clone(),
            planner,
            refine: self.refine.config(),
        })?;
        for n in notices {
            eprintln!("spacer: {n}");
        }
        Ok(engine)
    }
}

#[derive(Args)]
struct InputArgs {
    /// The overhead terrain image (PNG or JPEG).
    #[arg(long)]
    image: PathBuf,
    /// The preference context JSON (`{"version": 1, "pairs": [...]}`).
    #[arg(long)]
    prefs: PathBuf,
    /// Metres per image pixel.
    #[arg(long, default_value_t = 0.1)]
    resolution: f64,
}

#[derive(Args)]
struct CostmapArgs {
    #[command(flatten)]
    input: InputArgs,
    #[command(flatten)]
    engine: EngineArgs,
    /// Output file(s); the extension picks the format: .png, .npy, .pgm (+ .yaml). Repeatable.
    #[arg(long, required = true)]
    out: Vec<PathBuf>,
    /// Write Nav2 costmap_2d cost values (0-252 graded, 253 inscribed, 254 lethal, 255 unknown).
    #[arg(long)]
    nav2: bool,
    /// Costs at or above this are obstacles (Nav2 254, occupancy 100).
    #[arg(long)]
    lethal_above: Option<f32>,
    /// With --nav2: cells within this many metres of an obstacle get 253 (inscribed).
    #[arg(long, default_value_t = 0.0)]
    inscribed_radius: f64,
    /// Map-frame pose of the lower-left pixel, x,y,yaw (metres, radians), for the YAML.
    #[arg(long, default_value = "0,0,0")]
    origin: String,
    /// Also write a colour picture of the costmap over the image.
    #[arg(long)]
    render: Option<PathBuf>,
    /// Write the costmap a planner is given (what `spacer plan` plans on): each pixel's
    /// expected cost over the terrains it may be, softer than the default costmap, whose
    /// pixels lie nearly at their most likely terrain's cost. For an external planner.
    #[arg(long)]
    for_planning: bool,
}

#[derive(Args)]
struct PlanArgs {
    #[command(flatten)]
    input: InputArgs,
    #[command(flatten)]
    engine: EngineArgs,
    /// Start pixel X,Y.
    #[arg(long)]
    start: String,
    /// Goal pixel X,Y.
    #[arg(long)]
    goal: String,
    /// The path JSON to write.
    #[arg(long)]
    out: PathBuf,
    /// The overlay picture (image, costmap, path) to write.
    #[arg(long)]
    render: Option<PathBuf>,
    /// Also write the costmap (.png, .npy or .pgm).
    #[arg(long)]
    costmap_out: Option<PathBuf>,
}

#[derive(Args)]
struct ServeArgs {
    #[command(flatten)]
    engine: EngineArgs,
    /// Port to listen on.
    #[arg(long, default_value_t = 8080)]
    port: u16,
    /// Address to bind (127.0.0.1: only this machine can connect).
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// The served folder (example images and contexts the page can open).
    #[arg(long, default_value = "data/examples")]
    root: PathBuf,
    /// Metres per image pixel.
    #[arg(long, default_value_t = 0.1)]
    resolution: f64,
    /// A host name the page may be reached by besides this machine's loopback names (NAME or
    /// NAME:PORT; repeatable), for use with --bind 0.0.0.0.
    #[arg(long = "allow-host", value_name = "NAME")]
    allow_host: Vec<String>,
}

#[derive(Args)]
struct ElicitArgs {
    #[command(flatten)]
    input: InputArgs,
    #[command(flatten)]
    engine: EngineArgs,
    /// Start pixel X,Y.
    #[arg(long)]
    start: String,
    /// Goal pixel X,Y.
    #[arg(long)]
    goal: String,
    /// Where to save the context with the strengths found.
    #[arg(long)]
    out: PathBuf,
    /// Folder for the candidate pictures of each round.
    #[arg(long, default_value = "elicit-rounds")]
    render_dir: PathBuf,
    /// Paths proposed per round.
    #[arg(long, default_value_t = 3)]
    candidates: usize,
    /// Rounds per pair.
    #[arg(long, default_value_t = 2)]
    rounds: usize,
}

#[derive(Args)]
struct MakeExampleArgs {
    /// Folder to write terrain.png, prefs.json and example.json into.
    #[arg(long, default_value = "data/examples/demo")]
    out: PathBuf,
    /// Seed of the procedural textures.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Width in pixels.
    #[arg(long, default_value_t = 256)]
    width: u32,
    /// Height in pixels.
    #[arg(long, default_value_t = 256)]
    height: u32,
}

fn parse_point(text: &str, flag: &str) -> anyhow::Result<(u32, u32)> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y] = parts.as_slice() else {
        bail!("--{flag} {text:?}: give a pixel as X,Y (for example 12,240)");
    };
    let parse = |v: &str| {
        v.parse::<u32>()
            .with_context(|| format!("--{flag} {text:?}: {v:?} is not a pixel index"))
    };
    Ok((parse(x)?, parse(y)?))
}

fn parse_origin(text: &str) -> anyhow::Result<[f64; 3]> {
    let parts: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--origin {text:?}: give three numbers x,y,yaw"))?;
    let [x, y, yaw] = parts.as_slice() else {
        bail!("--origin {text:?}: give three numbers x,y,yaw");
    };
    Ok([*x, *y, *yaw])
}

fn load_inputs(input: &InputArgs) -> anyhow::Result<(image::RgbImage, PreferenceContext)> {
    if !(input.resolution.is_finite() && input.resolution > 0.0) {
        bail!(
            "--resolution {}: give a positive number of metres per image pixel",
            input.resolution
        );
    }
    let image = load_image(&input.image)?;
    let context = load_context(&input.prefs, Some(image.dimensions()))
        .with_context(|| format!("loading {}", input.prefs.display()))?;
    for warning in spacer_model::context_warnings(&context)? {
        eprintln!("spacer: warning: {}: {warning}", input.prefs.display());
    }
    Ok((image, context))
}

/// Checks that `path` ends in `.ext`, for `flag`, before any work.
fn check_extension(path: &std::path::Path, ext: &str, flag: &str) -> anyhow::Result<()> {
    let ok = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case(ext));
    if !ok {
        bail!("{flag} {}: give a .{ext} file", path.display());
    }
    Ok(())
}

fn costmap(args: CostmapArgs) -> anyhow::Result<()> {
    // Every argument is checked before the inputs are read or a model is loaded.
    let cfg = ExportConfig {
        resolution_m: args.input.resolution,
        origin: parse_origin(&args.origin)?,
        nav2: args.nav2,
        lethal_cost: args.lethal_above,
        inscribed_radius_m: args.inscribed_radius,
    };
    cfg.check()?;
    check_outputs(&args.out)?;
    if let Some(render) = &args.render {
        check_extension(render, "png", "--render")?;
    }
    args.engine.check()?;
    let (image, context) = load_inputs(&args.input)?;
    let engine = args.engine.engine()?;
    let progress = Progress::new();
    let planning = if args.for_planning {
        engine
            .method
            .planning_costmap(&image, &context, &progress)?
    } else {
        None
    };
    let raster = match planning {
        Some(c) => c,
        None => engine.method.costmap(&image, &context, &progress)?,
    };
    let cfg = ExportConfig {
        resolution_m: cfg.resolution_m * f64::from(image.width()) / f64::from(raster.width()),
        ..cfg
    };
    let mut written = write_costmaps(&args.out, &raster, &cfg)?;
    if let Some(render) = &args.render {
        let overlay = spacer_cli::render_overlay(&image, &raster, None, None, &Default::default());
        write_all_atomic(&[(render.clone(), png_bytes_rgb(&overlay)?)])?;
        written.push(render.clone());
    }
    for path in written {
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn plan(args: PlanArgs) -> anyhow::Result<()> {
    let start = parse_point(&args.start, "start")?;
    let goal = parse_point(&args.goal, "goal")?;
    check_extension(&args.out, "json", "--out")?;
    if let Some(render) = &args.render {
        check_extension(render, "png", "--render")?;
    }
    if let Some(out) = &args.costmap_out {
        check_outputs(std::slice::from_ref(out))?;
    }
    args.engine.check()?;
    let (image, context) = load_inputs(&args.input)?;
    let engine = args.engine.engine()?;
    let image_name = args.input.image.display().to_string();
    let req = PlanRequest {
        image_name: &image_name,
        image: &image,
        context: &context,
        start_px: start,
        goal_px: goal,
        resolution_m: args.input.resolution,
    };
    let run = plan_on_image(&engine, &req, &Progress::new())?;
    // Every output is made first, then all are written or none.
    let mut files = vec![(args.out.clone(), path_json_bytes(&run.file)?)];
    if let Some(render) = &args.render {
        files.push((render.clone(), png_bytes_rgb(&overlay_of(&image, &run))?));
    }
    if let Some(out) = &args.costmap_out {
        let cfg = ExportConfig {
            resolution_m: args.input.resolution * f64::from(image.width())
                / f64::from(run.raster.width()),
            ..ExportConfig::default()
        };
        files.extend(costmap_files(out, &run.raster, &cfg)?);
    }
    write_all_atomic(&files)?;
    println!(
        "wrote {} ({} waypoints, {:.1} m, cost {:.3})",
        args.out.display(),
        run.file.waypoints_px.len(),
        run.file.length_m,
        run.file.cost
    );
    for (path, _) in &files[1..] {
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    if !(args.resolution.is_finite() && args.resolution > 0.0) {
        bail!(
            "--resolution {}: give a positive number of metres per image pixel",
            args.resolution
        );
    }
    if !args.root.is_dir() {
        bail!(
            "--root {}: no such folder; give the folder of images the page may open",
            args.root.display()
        );
    }
    args.engine.check()?;
    let engine = args.engine.engine()?;
    let handle = start_server(
        ServeConfig {
            bind: args.bind,
            port: args.port,
            root: args.root.clone(),
            cell_size_m: args.resolution,
            allow_hosts: args.allow_host.clone(),
            stop_on_ctrl_c: true,
            ..ServeConfig::default()
        },
        engine,
    )?;
    println!(
        "spacer serve: open {} (serving {}; Ctrl-C stops)",
        handle.url(),
        args.root.display()
    );
    handle.wait();
    Ok(())
}

fn elicit(args: ElicitArgs) -> anyhow::Result<()> {
    let start = parse_point(&args.start, "start")?;
    let goal = parse_point(&args.goal, "goal")?;
    check_extension(&args.out, "json", "--out")?;
    if !(2..=5).contains(&args.candidates) {
        bail!(
            "--candidates {}: give 2 to 5 paths per round",
            args.candidates
        );
    }
    if args.rounds == 0 {
        bail!("--rounds 0: give at least one round per pair");
    }
    args.engine.check()?;
    let (image, ordered) = load_inputs(&args.input)?;
    let engine = args.engine.engine()?;
    let mut elicitation = Elicitation::new(
        ordered,
        ElicitConfig {
            n_candidates: args.candidates,
            rounds_per_pair: args.rounds,
        },
    )?;
    let image_name = args.input.image.display().to_string();
    // Every candidate's costmap is of the same image: encode it once, once the request is
    // known to be good.
    PlanRequest {
        image_name: &image_name,
        image: &image,
        context: &elicitation.estimate(),
        start_px: start,
        goal_px: goal,
        resolution_m: args.input.resolution,
    }
    .check()?;
    let prepared = engine.method.prepare(&image, &Progress::new())?;
    let stdin = std::io::stdin();
    let mut lines = stdin.lock().lines();
    while let Some(pair) = elicitation.current_pair() {
        let round = elicitation.round();
        println!(
            "round {} of {} (pair {}): candidate paths",
            round + 1,
            elicitation.total_rounds(),
            pair + 1
        );
        for (i, ctx) in elicitation.candidate_contexts().iter().enumerate() {
            let req = PlanRequest {
                image_name: &image_name,
                image: &image,
                context: ctx,
                start_px: start,
                goal_px: goal,
                resolution_m: args.input.resolution,
            };
            let run = plan_on_prepared_image(&engine, &req, &prepared, &Progress::new())?;
            let file = args
                .render_dir
                .join(format!("round-{}-path-{}.png", round + 1, i + 1));
            write_atomic(&file, &png_bytes_rgb(&overlay_of(&image, &run))?)?;
            println!(
                "  path {}: {} ({:.1} m)",
                i + 1,
                file.display(),
                run.file.length_m
            );
        }
        let n = elicitation.candidate_strengths().len();
        let pick = loop {
            print!("which path is best? [1-{n}] ");
            std::io::stdout().flush().ok();
            let Some(line) = lines.next() else {
                bail!("no answer on standard input; the context was not saved");
            };
            match line?.trim().parse::<usize>() {
                Ok(k) if (1..=n).contains(&k) => break k - 1,
                _ => println!("type a number from 1 to {n}"),
            }
        };
        elicitation.choose(pick)?;
    }
    let context = elicitation.estimate();
    context.save_atomic(&args.out)?;
    let strengths: Vec<String> = context
        .iter()
        .map(|p| format!("{:.3}", p.strength))
        .collect();
    println!(
        "saved {} (strengths {})",
        args.out.display(),
        strengths.join(", ")
    );
    Ok(())
}

fn make_example(args: MakeExampleArgs) -> anyhow::Result<()> {
    let cfg = ExampleConfig {
        width: args.width,
        height: args.height,
        seed: args.seed,
    };
    for written in write_example(&args.out, &cfg)? {
        println!("wrote {}", written.display());
    }
    Ok(())
}

fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let engine = args.engine.engine()?;
    let example = args
        .example
        .unwrap_or_else(spacer_cli::default_example_manifest);
    let outputs = spacer_cli::run_demo(&engine, &example, &args.out)
        .with_context(|| format!("running the demo on {}", example.display()))?;
    println!(
        "demo: costmap by {}, path of {:.1} m",
        outputs.method, outputs.length_m
    );
    for (what, path) in [
        ("costmap (colour)", &outputs.costmap_png),
        ("costmap (16-bit)", &outputs.costmap_png16),
        ("overlay + path", &outputs.overlay_png),
        ("path JSON", &outputs.path_json),
    ] {
        println!("  {what}: {}", path.display());
    }
    Ok(())
}

/// mimalloc keeps freed pages for reuse: the kernels' large activation buffers (33 MB at batch 8,
/// 128 px, 64 channels) are above glibc's largest mmap threshold (32 MB), so with the system
/// allocator every one of them is a fresh mapping whose pages fault in on first touch (about a
/// fifth of a bf16 decoder pass; docs/KERNELS.md, "Allocation").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    spacer_cli::exit_status(run())
}

fn run() -> anyhow::Result<()> {
    spacer_cli::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    cli.precision.apply();
    match cli.command {
        Command::Costmap(args) => costmap(args),
        Command::Plan(args) => plan(args),
        Command::Serve(args) => serve(args),
        Command::Elicit(args) => elicit(args),
        Command::MakeExample(args) => make_example(args),
        Command::Demo(args) => demo(args),
    }
}
