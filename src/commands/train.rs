//! `edmpose train`: the EDM regressor on synthetic data, with a JSON record of the run.

use anyhow::{Context, Result};
use edmpose::Robot;

pub fn train(
    robot: &Robot,
    cfg: &edmpose::regress::train::TrainConfig,
    out: &std::path::Path,
) -> Result<()> {
    let names = robot.keypoint_names();
    eprintln!(
        "training a {} regressor for {}: {} samples, {} epochs, seed {}",
        cfg.features.as_str(),
        robot.model.name(),
        cfg.samples,
        cfg.epochs,
        cfg.seed
    );
    let report = edmpose::regress::train::train(
        &robot.model,
        &names,
        &robot.keypoint_links,
        &robot.point_set,
        cfg,
        out,
    )
    .context("training")?;
    let command: Vec<String> = std::env::args().collect();
    let revision = std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let record = serde_json::json!({
        "command": command.join(" "),
        "git_revision": revision,
        "robot": robot.model.name(),
        "weights": out.file_name().map(|n| n.to_string_lossy().to_string()),
        "report": report,
    });
    let sidecar = out.with_extension("json");
    std::fs::write(&sidecar, serde_json::to_string_pretty(&record)? + "\n")
        .with_context(|| format!("writing {}", sidecar.display()))?;
    eprintln!(
        "wrote {} and {}: final loss {:.4} (angle {:.4}, EDM {:.4}), validation error {:.2}° in {:.0} s",
        out.display(),
        sidecar.display(),
        report.final_loss,
        report.final_angle_loss,
        report.final_edm_loss,
        report.validation_mae_deg,
        report.seconds
    );
    Ok(())
}
