//! `edmpose eval`: every frame of DREAM-format folders, frames in parallel, scored against
//! their ground truth; tables, JSON and plots.

use super::{estimate_frame, observation};
use crate::args::InitArgs;
use anyhow::{Context, Result};
use edmpose::frame::LoadedFrame;
use edmpose::Robot;
use std::path::PathBuf;

/// One dataset × start's scores per iteration count.
pub struct EvalRun {
    pub dataset: PathBuf,
    pub init: edmpose::InitMode,
    pub frames: usize,
    pub skipped: usize,
    pub rows: Vec<crate::score::ResultRow>,
    /// The scored frames' names, and per iteration count their scores (same order).
    pub frame_names: Vec<String>,
    pub scores: Vec<Vec<crate::score::FrameScore>>,
}

pub struct EvalOutputs<'a> {
    pub json: Option<&'a std::path::Path>,
    pub plot: Option<&'a std::path::Path>,
    pub plot_calibration: Option<&'a std::path::Path>,
    pub max_frames: Option<usize>,
    pub jobs: Option<usize>,
    /// Score the estimates' and the truth's silhouettes against the mask (`--mask-iou`).
    pub mask_iou: bool,
}

pub fn eval(robot: &Robot, args: &InitArgs, datasets: &[PathBuf], outs: EvalOutputs) -> Result<()> {
    let (json_out, plot) = (outs.json, outs.plot);
    let iterations = args.iterations(&[0, 3]);
    let mut runs = Vec::new();
    let jobs = outs
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    for init in args.inits() {
        // One estimator per worker, built once and reused over the datasets.
        // Each worker's CPU rasterizer gets its share of the cores (with one worker, all).
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = if jobs > 1 { (cores / jobs).max(1) } else { 0 };
        let mut estimators = (0..jobs)
            .map(|_| args.estimator_with_threads(robot, init, &iterations, threads))
            .collect::<Result<Vec<_>>>()?;
        // Per worker, with `--mask-iou`: a renderer at the mask's resolution (full meshes),
        // built for the first frame of each size.
        let mut oracles: Vec<Option<MaskOracle>> = (0..jobs).map(|_| None).collect();
        let meshes = if outs.mask_iou {
            robot.visual_meshes()?
        } else {
            Default::default()
        };
        for dir in datasets {
            let mut frames = edmpose::dataset::list_frames(dir)?;
            frames.truncate(outs.max_frames.unwrap_or(usize::MAX));
            let score = |estimator: &mut edmpose::Estimator,
                         oracle: &mut Option<MaskOracle>,
                         path: &PathBuf| {
                let frame = LoadedFrame::read(robot, path, None)?;
                let camera_from_base = args.camera_pose(robot, &frame)?;
                let mask = if iterations.iter().any(|&k| k > 0) {
                    args.mask(&frame)?
                } else {
                    None
                };
                let obs = observation(&frame, mask.as_deref(), camera_from_base);
                let ests = estimate_frame(robot, estimator, &frame, &obs, &iterations)
                    .with_context(|| format!("estimating {}", path.display()))?;
                let mut mask_iou = match (&mask, outs.mask_iou) {
                    (Some(mask), true) => {
                        let o = MaskOracle::ready(oracle, robot, &meshes, &frame, threads, args)?;
                        let truth = o.iou(
                            mask,
                            &frame.intrinsics,
                            &frame.true_joints(robot)?,
                            &frame.true_held(robot),
                            &frame.true_camera_from_base(robot)?,
                        )?;
                        o.keep_as_truth();
                        Some((o, truth))
                    }
                    _ => None,
                };
                ests.iter()
                    .map(|e| {
                        let mut s = crate::score::score_frame(
                            robot,
                            &frame,
                            e,
                            &estimator.aliases_of(&e.joints),
                            e.timing.initializer_ms + e.timing.refine_ms,
                        )?;
                        if let (Some((o, truth)), Some(mask)) = (&mut mask_iou, &mask) {
                            let estimate = o.iou(
                                mask,
                                &frame.intrinsics,
                                &e.joints,
                                &e.held,
                                &e.camera_from_base,
                            )?;
                            let (differ_px, truth_px) = o.vote(mask);
                            s.mask_iou = Some(crate::score::MaskIou {
                                estimate,
                                truth: *truth,
                                differ_px,
                                truth_px,
                            });
                        }
                        Ok(s)
                    })
                    .collect::<Result<Vec<crate::score::FrameScore>>>()
            };
            // Worker w takes frames w, w + jobs, …; the results go back in frame order.
            let mut results: Vec<Option<Result<Vec<crate::score::FrameScore>>>> =
                (0..frames.len()).map(|_| None).collect();
            std::thread::scope(|scope| {
                let handles: Vec<_> = estimators
                    .iter_mut()
                    .zip(oracles.iter_mut())
                    .enumerate()
                    .map(|(w, (estimator, oracle))| {
                        let (frames, score) = (&frames, &score);
                        scope.spawn(move || {
                            (w..frames.len())
                                .step_by(jobs)
                                .map(|i| (i, score(estimator, oracle, &frames[i])))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                for h in handles {
                    for (i, r) in h.join().expect("an eval worker panicked") {
                        results[i] = Some(r);
                    }
                }
            });
            let mut scores: Vec<Vec<crate::score::FrameScore>> = vec![Vec::new(); iterations.len()];
            let mut frame_names = Vec::new();
            let mut skipped = 0;
            for (path, result) in frames.iter().zip(results) {
                match result.expect("every frame was scored") {
                    Ok(s) => {
                        frame_names.push(
                            path.file_name()
                                .map(|n| n.to_string_lossy().to_string())
                                .unwrap_or_default(),
                        );
                        for (k, sc) in s.into_iter().enumerate() {
                            scores[k].push(sc);
                        }
                    }
                    Err(e) => {
                        skipped += 1;
                        eprintln!("warning: skipping {}: {e:#}", path.display());
                    }
                }
            }
            let estimator = &estimators[0];
            let observed = estimator.keypoint_observed(args.camera_pose.is_some());
            let rows: Vec<_> = iterations
                .iter()
                .zip(&scores)
                .map(|(&k, s)| crate::score::aggregate(robot, k, s))
                .collect();
            let title = format!(
                "{} (init {}, solver {}, camera {})",
                dir.display(),
                init.as_str(),
                args.solver.as_str(),
                if args.camera_pose.is_some() {
                    "known"
                } else {
                    "unknown"
                }
            );
            print_table(robot, &title, scores[0].len(), skipped, &observed, &rows);
            runs.push(EvalRun {
                dataset: dir.clone(),
                init,
                frames: scores[0].len(),
                skipped,
                rows,
                frame_names,
                scores,
            });
        }
    }
    if let Some(path) = json_out {
        let sets: Vec<_> = runs
            .iter()
            .map(|r| crate::output::EvalDataset {
                path: r.dataset.display().to_string(),
                init: r.init.as_str().to_string(),
                solver: args.solver.as_str().to_string(),
                camera: if args.camera_pose.is_some() {
                    "known"
                } else {
                    "unknown"
                }
                .to_string(),
                frames: r.frames,
                skipped: r.skipped,
                results: r.rows.clone(),
                per_frame: iterations
                    .iter()
                    .zip(&r.scores)
                    .map(|(&k, fs)| crate::output::PerFrameRun {
                        iterations: k,
                        frames: r
                            .frame_names
                            .iter()
                            .zip(fs)
                            .map(|(name, s)| crate::output::PerFrame {
                                frame: name.clone(),
                                error_deg: s.joint_error_deg.clone(),
                                sigma_deg: s.sigma_deg.clone(),
                                observed: s.observed.clone(),
                                ambiguous: s.ambiguous.clone(),
                                noise: s.noise.into(),
                                mask_iou: s.mask_iou,
                            })
                            .collect(),
                    })
                    .collect(),
            })
            .collect();
        let doc = crate::output::EvalDoc { datasets: sets };
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = outs.plot_calibration {
        let last = iterations.len() - 1;
        let names = robot.model.joint_names();
        let short = short_joint_names(&names);
        let series: Vec<crate::plot::Series> = short
            .iter()
            .enumerate()
            .map(|(i, label)| crate::plot::Series {
                label: label.clone(),
                points: runs
                    .iter()
                    .flat_map(|r| r.scores[last].iter())
                    .map(|s| (s.sigma_deg[i], s.joint_error_deg[i]))
                    .collect(),
            })
            .collect();
        let title = format!(
            "error vs reported σ ({} iterations, camera {})",
            iterations[last],
            if args.camera_pose.is_some() {
                "known"
            } else {
                "unknown"
            }
        );
        crate::plot::calibration_plot(
            path,
            &title,
            "reported 1σ (°)",
            "absolute error (°)",
            &series,
            (0.01, 360.0),
        )?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = plot {
        let series: Vec<crate::plot::Series> = runs
            .iter()
            .map(|r| crate::plot::Series {
                label: format!(
                    "{} · {}",
                    r.dataset
                        .file_name()
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default(),
                    r.init.as_str()
                ),
                points: r
                    .rows
                    .iter()
                    .map(|row| (row.iterations as f64, row.mae_deg_all))
                    .collect(),
            })
            .collect();
        let title = format!(
            "mean joint error vs iterations ({}, camera {})",
            args.solver.as_str(),
            if args.camera_pose.is_some() {
                "known"
            } else {
                "unknown"
            }
        );
        crate::plot::line_plot(
            path,
            &title,
            "iterations",
            "mean error, all joints (°)",
            &series,
        )?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// Column headers for joints: the names without their common `prefix_` and a `_joint`
/// suffix (`panda_joint1` → `joint1`, `shoulder_pan_joint` → `shoulder_pan`).
pub fn short_joint_names(names: &[&str]) -> Vec<String> {
    let stripped: Vec<&str> = names
        .iter()
        .map(|n| n.strip_suffix("_joint").unwrap_or(n))
        .collect();
    let first = stripped.first().copied().unwrap_or("");
    let mut prefix = first.len();
    for n in &stripped[1..] {
        prefix = prefix.min(
            first
                .bytes()
                .zip(n.bytes())
                .take_while(|(a, b)| a == b)
                .count(),
        );
    }
    // Cut only at an underscore, and never the whole name.
    let cut = first[..prefix].rfind('_').map_or(0, |i| i + 1);
    stripped
        .iter()
        .map(|n| {
            let s = &n[cut.min(n.len())..];
            if s.is_empty() { n } else { s }.to_string()
        })
        .collect()
}

pub fn print_table(
    robot: &Robot,
    title: &str,
    frames: usize,
    skipped: usize,
    observed: &[bool],
    rows: &[crate::score::ResultRow],
) {
    println!("\n{title}: {frames} frames ({skipped} skipped)");
    let names = robot.model.joint_names();
    let short: Vec<String> = short_joint_names(&names)
        .into_iter()
        .zip(observed)
        .map(|(n, o)| format!("{n}{}", if *o { "" } else { "*" }))
        .collect();
    print!("{:>5}", "iter");
    let width: Vec<usize> = short.iter().map(|s| s.chars().count().max(8)).collect();
    for (s, w) in short.iter().zip(&width) {
        print!(" {s:>w$}");
    }
    println!(
        " {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "observed", "all", "top50", "alias", "ADD mm", "ms"
    );
    for r in rows {
        print!("{:>5}", r.iterations);
        for (n, w) in names.iter().zip(&width) {
            print!(" {:>w$.2}", r.mae_deg[*n].as_f64().unwrap_or(f64::NAN));
        }
        println!(
            " {:>9.2} {:>8.2} {:>8.2} {:>8.2} {:>8.1} {:>8.2}",
            r.mae_deg_observed,
            r.mae_deg_all,
            r.top50_mae_deg_observed,
            r.alias_mae_deg_observed,
            r.add_mm,
            r.ms_per_frame
        );
    }
    for r in rows.iter().filter(|r| r.ms_per_stage.len() > 1) {
        let parts: Vec<String> = r
            .ms_per_stage
            .iter()
            .map(|(k, v)| format!("{k} {:.1}", v.as_f64().unwrap_or(f64::NAN)))
            .collect();
        println!("{:>5}  ms by stage: {}", r.iterations, parts.join(", "));
    }
    println!("(fraction of frames within 2σ per joint; the confidence's summary)");
    for r in rows {
        print!("{:>5}", r.iterations);
        for (n, w) in names.iter().zip(&width) {
            print!(" {:>w$.2}", r.calibration[*n].as_f64().unwrap_or(f64::NAN));
        }
        println!(
            "  observed {:.0} %, unobserved mean {:.1}°, >{:.0}° off flagged {:.0} %",
            r.observed_fraction * 100.0,
            r.mae_deg_unobserved,
            crate::score::WRONG_DEG,
            r.wrong_flagged_fraction * 100.0
        );
    }
    for r in rows {
        if let Some(f) = r.failure_split {
            println!(
                "{:>5}  failures (a joint before the last > {:.0}° off, or the last > {:.0}°): {}; \
                 where the silhouettes differ the mask prefers the truth in {} (the search lost \
                 it), the estimate in {} (the evidence is wrong), neither in {} (a tie)",
                r.iterations,
                crate::score::FAILURE_DEG,
                crate::score::WRONG_DEG,
                f.failures,
                f.truth_fits_better,
                f.estimate_fits_better,
                f.tie
            );
        }
    }
    for h in robot.model.held_joints() {
        let values: Vec<String> = rows
            .iter()
            .filter_map(|r| {
                let v = r.held_joint_mae.get(&h.name)?.as_f64()?;
                Some(format!("{v:.2} (iter {})", r.iterations))
            })
            .collect();
        if !values.is_empty() {
            println!(
                "held joint {}: mean error {} {}",
                h.name,
                if h.prismatic { "mm" } else { "deg" },
                values.join(", ")
            );
        }
    }
    println!(
        "(mean absolute error, degrees; * = not observed by the input; alias = observed error \
         up to the exact keypoint aliases)"
    );
}

/// `eval --mask-iou`'s renderer: silhouettes at the observed mask's own resolution with the
/// full meshes, scored by their IoU with it.
struct MaskOracle {
    renderer: edmpose::render::SilhouetteRenderer,
    out: Vec<edmpose::render::RenderOutput>,
    /// The last render's silhouette, and the truth's (after [`Self::keep_as_truth`]).
    silhouette: Vec<bool>,
    truth: Vec<bool>,
    size: (u32, u32),
}

impl MaskOracle {
    /// `slot`'s renderer, (re)built for `frame`'s image size.
    fn ready<'a>(
        slot: &'a mut Option<MaskOracle>,
        robot: &Robot,
        meshes: &[edmpose::robot::LinkMesh],
        frame: &LoadedFrame,
        threads: usize,
        args: &InitArgs,
    ) -> Result<&'a mut MaskOracle> {
        let size = (frame.intrinsics.width, frame.intrinsics.height);
        if slot.as_ref().is_none_or(|o| o.size != size) {
            let backend = match args.backend() {
                edmpose::render::BackendKind::Cpu => {
                    edmpose::render::RenderBackend::Cpu { threads }
                }
                kind => edmpose::render::RenderBackend::open(kind)?,
            };
            let renderer = edmpose::render::SilhouetteRenderer::with_backend(
                backend,
                &robot.model,
                meshes,
                size.0,
                size.1,
                1,
            )?;
            *slot = Some(MaskOracle {
                renderer,
                out: vec![edmpose::render::RenderOutput::new(size.0, size.1)],
                silhouette: Vec::new(),
                truth: Vec::new(),
                size,
            });
        }
        Ok(slot.as_mut().expect("built"))
    }

    /// The last render's silhouette kept as the truth's.
    fn keep_as_truth(&mut self) {
        self.truth.clone_from(&self.silhouette);
    }

    /// Where the last render's silhouette and the truth's differ: how many pixels, and how
    /// many of those `mask` agrees with the truth on.
    fn vote(&self, mask: &[bool]) -> (usize, usize) {
        let (mut differ, mut truth) = (0, 0);
        for ((&s, &t), &m) in self.silhouette.iter().zip(&self.truth).zip(mask) {
            if s != t {
                differ += 1;
                truth += usize::from(t == m);
            }
        }
        (differ, truth)
    }

    /// The IoU of the silhouette of (`q`, `held`, `camera_from_base`) with `mask`.
    fn iou(
        &mut self,
        mask: &[bool],
        intrinsics: &edmpose::geometry::PinholeIntrinsics,
        q: &[f64],
        held: &[f64],
        camera_from_base: &nalgebra::Isometry3<f64>,
    ) -> Result<f64> {
        self.renderer.render(
            intrinsics,
            &[edmpose::render::Hypothesis::new(q, *camera_from_base).with_held(held)],
            &mut self.out,
            edmpose::render::Readback::Silhouette,
        )?;
        self.silhouette.clear();
        self.silhouette
            .extend(self.out[0].link.iter().map(|&l| l != 0));
        Ok(edmpose::render::metrics::iou(&self.silhouette, mask))
    }
}
