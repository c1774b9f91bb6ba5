//! `cybo`: see `cybo --help`.

use anyhow::Context;
use clap::Parser;
use cybo_cli::cli::{
    BenchArgs, Cli, Command, ConfigArgs, PlanArgs, RunArgs, SchemaArgs, ServeArgs, SimCommand, UpArgs, ValidateArgs,
};
use cybo_runtime::{Config, config::process_env, init_tracing, shutdown};
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Validate(args) => validate(&args),
        Command::Schema(args) => schema(&args),
        Command::Up(args) => report(run_async(up(args))),
        Command::Serve(args) => report(run_async(serve(args))),
        Command::Bench(args) => report(run_async(bench(args))),
        Command::Plan(args) => report(run_async(plan(args))),
        Command::Sim(cmd) => report(sim(cmd)),
        Command::Run(args) => match run_async(run(args)) {
            Ok(true) => ExitCode::SUCCESS,
            Ok(false) => ExitCode::from(3),
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::FAILURE
            }
        },
    }
}

fn report(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run_async<T, F: std::future::Future<Output = anyhow::Result<T>>>(f: F) -> anyhow::Result<T> {
    let runtime =
        tokio::runtime::Builder::new_multi_thread().enable_all().build().context("cannot start the tokio runtime")?;
    let result = runtime.block_on(f);
    // Flush exported traces while the runtime (the exporter's channel) still runs.
    cybo_runtime::telemetry::shutdown();
    // The servers have drained (or hit their drain timeout) by now; anything
    // still running is an abandoned connection and must not delay the exit.
    runtime.shutdown_timeout(std::time::Duration::from_millis(100));
    result
}

fn load(args: &ConfigArgs, service: &str) -> anyhow::Result<Config> {
    let config = Config::load(args.config.as_deref(), &process_env())?;
    cybo_runtime::telemetry::init(&config.log, service)?;
    Ok(config)
}

async fn up(args: UpArgs) -> anyhow::Result<()> {
    let config = load(&args.config, "cybo")?;
    // One /metrics for the whole process (all six services).
    let metrics = cybo_runtime::metrics::start(&config.telemetry).await;
    let up = cybo_cli::up::start(&config).await?;
    print!("{}", up.table());
    if let Some(m) = &metrics {
        println!("{:<12} {:<22} Prometheus: http://{}/metrics", "metrics", m.addr(), m.addr());
    }
    println!("all six services up; ctrl-c or SIGTERM stops them (drain timeout {} ms)", config.server.drain_timeout_ms);
    shutdown::signal().await;
    up.shutdown().await?;
    println!("stopped");
    Ok(())
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = load(&args.config, &format!("cybo-{}", args.service))?;
    let config = args.with_backend(config)?;
    let _metrics = cybo_runtime::metrics::start(&config.telemetry).await;
    let addr = args.listen.unwrap_or_else(|| args.service.listen(&config));
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    let local = listener.local_addr().context("listener has no local address")?;
    println!("{} listening on {local}", args.service);
    args.service.run(config, listener, shutdown::signal()).await?;
    Ok(())
}

fn validate(args: &ValidateArgs) -> ExitCode {
    let outcome = cybo_cli::validate::validate_file(&args.file);
    let text = outcome.report(&args.file.display().to_string());
    // The verdict is the command's output; only an unreadable file is an error.
    if matches!(outcome, cybo_cli::validate::Outcome::Io(_)) {
        eprint!("{text}");
    } else {
        print!("{text}");
    }
    ExitCode::from(outcome.exit_code())
}

fn schema(args: &SchemaArgs) -> ExitCode {
    let schema = if args.strict { cybo_model::plan_json_schema_strict() } else { cybo_model::plan_json_schema() };
    match serde_json::to_string_pretty(&schema) {
        Ok(text) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: cannot encode the schema: {e}");
            ExitCode::FAILURE
        }
    }
}

async fn run(args: RunArgs) -> anyhow::Result<bool> {
    use cybo_cli::run as r;
    let mut config = Config::load(args.config.config.as_deref(), &process_env())?;
    quiet_by_default(&mut config, "warn");
    init_tracing(&config.log)?;
    let scenes = r::builtin_scenes();
    let scene = match &args.scene {
        Some(s) => s.clone(),
        None => r::pick_scene(&args.instruction, &scenes).with_context(|| {
            let names: Vec<&str> = scenes.iter().map(|(n, _)| n.as_str()).collect();
            format!("no built-in scene fits {:?}; pick one with --scene ({})", args.instruction, names.join(", "))
        })?,
    };
    // A scene file goes to the bridge as its text (checked here first, so
    // a bad file is reported with its path before anything starts).
    let (scene, scene_arg) = if scenes.iter().any(|(n, _)| *n == scene) {
        (scene.clone(), scene)
    } else if scene.ends_with(".toml") || std::path::Path::new(&scene).exists() {
        let text = std::fs::read_to_string(&scene).with_context(|| format!("cannot read the scene file {scene}"))?;
        let spec = cybo_sim::SceneSpec::from_toml(&text, &scene)?;
        (spec.scene.name.clone(), text)
    } else {
        (scene.clone(), scene)
    };
    let opts = cybo_agent::episode::EpisodeOptions {
        no_supervisor: args.no_supervisor,
        stable_frames: args.stable_frames,
        no_replan: args.no_replan,
        scene: Some(scene_arg),
        seed: args.seed,
        ..Default::default()
    };
    let printer = r::Printer { quiet: args.quiet };
    let started = std::time::Instant::now();
    let task_id = format!("run-{scene}-{}", args.seed);
    println!("task {task_id}: {:?} on scene {scene} (seed {})", args.instruction, args.seed);
    let (report, up) = if args.remote {
        let endpoints = r::endpoints(|s| Some(s.listen(&config))).context("incomplete endpoints")?;
        (r::run_task(&endpoints, &task_id, &args.instruction, &opts, &printer).await, None)
    } else {
        let up = cybo_cli::up::start(&r::ephemeral(config.clone())).await?;
        let endpoints = r::endpoints(|s| up.addr(s)).context("a service did not start")?;
        (r::run_task(&endpoints, &task_id, &args.instruction, &opts, &printer).await, Some(up))
    };
    if let Some(up) = up {
        up.shutdown().await?;
    }
    let report = report?;
    print!("{}", r::outcome_text(&report, started.elapsed().as_secs_f64()));
    Ok(report.success())
}

async fn bench(args: BenchArgs) -> anyhow::Result<()> {
    use cybo_cli::bench as b;
    let mut config = Config::load(args.config.config.as_deref(), &process_env())?;
    // the episodes' warnings (a stance not found, say) would break
    // into the progress bar; each episode's outcome is in its JSON file
    quiet_by_default(&mut config, "error");
    init_tracing(&config.log)?;
    let scenes = match &args.scenes {
        Some(dir) => b::suite_from_dir(dir)?,
        None if args.suite == "paper" => b::paper_suite(),
        None => anyhow::bail!("unknown suite {:?} (known: paper)", args.suite),
    };
    let mut variants = Vec::new();
    for v in &args.variants {
        let known: Vec<&str> = b::Variant::ALL.iter().map(|v| v.name()).collect();
        variants.push(
            b::Variant::parse(v.trim())
                .with_context(|| format!("unknown variant {v:?} (known: {})", known.join(", ")))?,
        );
    }
    anyhow::ensure!(args.seeds >= 1, "--seeds must be at least 1");
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let seeds: Vec<u64> = (args.first_seed..args.first_seed + args.seeds).collect();
    let plan = b::BenchPlan { scenes, seeds, variants: variants.clone(), jobs, out: Some(args.out.clone()) };
    let total = plan.scenes.len() * plan.seeds.len() * plan.variants.len();
    eprintln!(
        "{total} episodes ({} scenes x {} seeds x {} variants) on {jobs} workers",
        plan.scenes.len(),
        plan.seeds.len(),
        plan.variants.len()
    );
    let started = std::time::Instant::now();
    let results = b::run_bench(&config, &plan).await?;
    print!("{}", b::summary(&results, &variants));
    let errors: Vec<&b::EpisodeResult> = results.iter().filter(|r| r.error.is_some()).collect();
    if let Some(first) = errors.first() {
        println!(
            "{} episodes could not run; first error ({} seed {}): {}",
            errors.len(),
            first.scene,
            first.seed,
            first.error.as_deref().unwrap_or("")
        );
    }
    println!("wall time {:.1} s; one JSON file per episode in {}", started.elapsed().as_secs_f64(), args.out.display());
    Ok(())
}

/// `run` and `bench` print their own progress: unless logging was
/// configured (`CYBO_LOG`, `log.filter`), the services log from `level` up
/// only, and nothing of each request.
fn quiet_by_default(config: &mut Config, level: &str) {
    if std::env::var_os("CYBO_LOG").is_none() && config.log.filter == "info" {
        config.log.filter = format!("{level},tower_http=off");
    }
}

async fn plan(args: PlanArgs) -> anyhow::Result<()> {
    let env = process_env();
    let (_, settings) = cybo_planner::settings::load(args.config.as_deref(), &env)?;
    let scene = match &args.scene {
        Some(s) => cybo_cli::scene_tools::scene_summary(&cybo_cli::scene_tools::load_scene(s)?, args.seed)?,
        None => Default::default(),
    };
    let json = cybo_planner::plan_command(&args.instruction, &scene, &settings, &env)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("{json}");
    Ok(())
}

fn sim(cmd: SimCommand) -> anyhow::Result<()> {
    match cmd {
        SimCommand::Show(args) => {
            let spec = cybo_cli::scene_tools::load_scene(&args.scene)?;
            println!("{}", cybo_cli::scene_tools::sim_show(&spec, args.seed, &args.out)?);
        }
        SimCommand::List => {
            for (name, instruction) in cybo_cli::run::builtin_scenes() {
                println!("{name:<18} {instruction}");
            }
        }
    }
    Ok(())
}
