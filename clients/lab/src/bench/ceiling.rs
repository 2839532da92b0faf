//! The ceilings: raw in-process ONNX Runtime throughput of every default model, paced and back to back, and the incremental TCN step.

use super::*;

/// Raw in-process throughput of each default model.
pub fn ceilings(cfg: &BenchConfig) -> anyhow::Result<Vec<Ceiling>> {
    let mut out = Vec::new();
    let budget = Duration::from_secs_f64(if cfg.quick { 0.3 } else { 1.0 });
    for dir in default_bundles(&cfg.repository, &[])? {
        let model = Arc::new(GateModel::load(&dir)?);
        let name = model.manifest.name.clone();
        let mut backend = exogate_ort::open_bundle(
            &model,
            SessionConfig {
                intra_threads: cfg.intra_threads,
            },
        )
        .map_err(anyhow::Error::msg)?;
        for batch in [1usize, 8, 32, 64] {
            let input = vec![0.1f32; batch * model.window_len()];
            backend.run(&input, batch)?; // warm
            let cpu0 = cpu_seconds(SELF_STAT);
            let started = Instant::now();
            let mut windows = 0usize;
            while started.elapsed() < budget || windows < 3 * batch {
                let o = backend.run(&input, batch)?;
                model.scorer.scores(&o, batch)?;
                windows += batch;
            }
            out.push(Ceiling {
                model: name.clone(),
                mode: "full-window".into(),
                batch,
                threads: cfg.intra_threads,
                per_second: windows as f64 / started.elapsed().as_secs_f64(),
                cpu_us_per_item: (cpu_seconds(SELF_STAT) - cpu0) * 1e6 / windows as f64,
            });
        }
        out.push(paced_ceiling(&model, &mut backend, cfg.quick)?);
        if let Some(tcn) = model.incremental.model() {
            // The kernel the server runs (detected) first, then the slower ones side by side.
            let detected = tcn.kernel();
            let mut kernels = vec![detected];
            kernels.extend(
                [Kernel::Avx512, Kernel::Avx2, Kernel::Scalar]
                    .into_iter()
                    .filter(|k| *k != detected && k.available()),
            );
            let c = model.channels();
            for kernel in kernels {
                let mut tcn = (**tcn).clone();
                tcn.set_kernel(kernel)?;
                let mode = if kernel == detected {
                    "incremental".to_string()
                } else {
                    format!("incremental, {} kernel", kernel.name())
                };
                for batch in [1usize, 16, 64, 256] {
                    let mut states: Vec<_> = (0..batch).map(|_| tcn.new_state()).collect();
                    let mut scratch = TcnScratch::default();
                    let mut outv = Vec::new();
                    let input = vec![0.1f32; batch * c];
                    let cpu0 = cpu_seconds(SELF_STAT);
                    let started = Instant::now();
                    let mut samples = 0usize;
                    while started.elapsed() < budget || samples < 3 * batch {
                        let mut refs: Vec<_> = states.iter_mut().collect();
                        tcn.step(&mut refs, &input, &mut outv, &mut scratch);
                        samples += batch;
                    }
                    out.push(Ceiling {
                        model: name.clone(),
                        mode: mode.clone(),
                        batch,
                        threads: 1,
                        per_second: samples as f64 / started.elapsed().as_secs_f64(),
                        cpu_us_per_item: (cpu_seconds(SELF_STAT) - cpu0) * 1e6 / samples as f64,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Mode of the ceiling run one window at a time, a device's control period apart.
pub(super) const PACED: &str = "full-window, paced at 175 Hz";

/// One window at a time with a device's control period (1/175 s) of sleep before each: a light
/// fleet's load, where every run starts with the model's weights gone from the caches (this
/// shared machine's other tenants evict them within the period). The median run's time on the
/// CPU (the run never blocks, so its wall time); the fair denominator of the server's CPU per
/// decision at light load, where back-to-back runs of the hot ceiling are not what happens.
pub(super) fn paced_ceiling(
    model: &GateModel,
    backend: &mut dyn exogate_gate::infer::Backend,
    quick: bool,
) -> anyhow::Result<Ceiling> {
    let input = vec![0.1f32; model.window_len()];
    let runs = if quick { 40 } else { 200 };
    let mut took = Vec::with_capacity(runs);
    for _ in 0..runs {
        std::thread::sleep(Duration::from_secs_f64(1.0 / SAMPLE_RATE));
        let t = Instant::now();
        let o = backend.run(&input, 1)?;
        model.scorer.scores(&o, 1)?;
        took.push(t.elapsed().as_secs_f64() * 1e6);
    }
    took.sort_by(f64::total_cmp);
    let median = percentile(&took, 0.5);
    Ok(Ceiling {
        model: model.manifest.name.clone(),
        mode: PACED.into(),
        batch: 1,
        threads: 1,
        per_second: 1e6 / median,
        cpu_us_per_item: median,
    })
}

/// The in-process ceiling (raw ONNX Runtime and the incremental step), printed as it goes.
pub(super) fn measure_ceiling(cfg: &BenchConfig) -> anyhow::Result<Vec<Ceiling>> {
    eprintln!("ceiling: raw ONNX Runtime and incremental step throughput");
    let ceiling = tokio::task::block_in_place(|| ceilings(cfg))?;
    for c in &ceiling {
        eprintln!(
            "  {:22} {:12} batch {:>3}: {:>10.0}/s",
            c.model, c.mode, c.batch, c.per_second
        );
    }
    Ok(ceiling)
}
