//! Training-curve pictures (PNG) with plotters. Text needs a TrueType font: the first of a few
//! common system fonts that exists is used (`fonts-dejavu-core` on Debian); without one the
//! curve is drawn without labels.

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::prelude::*;

use crate::train::CurvePoint;

const FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn register_font() -> bool {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *REGISTERED.get_or_init(|| {
        for path in FONTS {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Draws training loss (blue) and validation loss (red, when present) against steps, log scale.
///
/// # Errors
/// When the file cannot be written.
pub fn training_curve(path: &Path, title: &str, curve: &[CurvePoint]) -> Result<()> {
    let text = register_font();
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let values: Vec<f64> = curve
        .iter()
        .flat_map(|p| [Some(p.train_loss), p.val_loss])
        .flatten()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let (lo, hi) = values.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if values.is_empty() { (1e-3, 1.0) } else { (lo * 0.8, hi * 1.25) };
    let max_step = curve.last().map_or(1, |p| p.step).max(1);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text {
        60
    } else {
        5
    });
    if text {
        builder.caption(title, ("sans-serif", 22));
    }
    let mut chart = builder
        .build_cartesian_2d(0..max_step, (lo..hi).log_scale())
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    }
    let train: Vec<(usize, f64)> = curve.iter().map(|p| (p.step, p.train_loss)).collect();
    let val: Vec<(usize, f64)> =
        curve.iter().filter_map(|p| p.val_loss.map(|v| (p.step, v))).collect();
    let s = chart
        .draw_series(LineSeries::new(train, BLUE.stroke_width(2)))
        .map_err(|e| anyhow!("{e}"))?;
    if text {
        s.label("train").legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    }
    let s =
        chart.draw_series(LineSeries::new(val, RED.stroke_width(2))).map_err(|e| anyhow!("{e}"))?;
    if text {
        s.label("validation").legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(())
}
