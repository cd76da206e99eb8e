//! Pictures (PNG) with plotters: training curves, and grouped bars for the experiment tables. Text needs a TrueType font: the first of a few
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

/// Registers the first system font found as `sans-serif`; false when there is none.
pub fn register_font() -> bool {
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

/// One series of a bar chart: its name, colour and a value per group (`None`: no bar).
pub struct BarSeries {
    /// Legend text.
    pub name: String,
    /// Fill colour.
    pub colour: RGBColor,
    /// One value per group.
    pub values: Vec<Option<f64>>,
}

/// Grouped bars in [0, 1] (success rates): one group per label, one bar per series in each.
///
/// # Errors
/// When the file cannot be written.
pub fn grouped_bars(
    path: &Path,
    title: &str,
    groups: &[String],
    series: &[BarSeries],
) -> Result<()> {
    let text = register_font();
    let err = |e: &dyn std::fmt::Display| anyhow!("{}: {e}", path.display());
    let root = BitMapBackend::new(path, (960, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let n = series.len().max(1) as f64;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text {
        50
    } else {
        5
    });
    if text {
        builder.caption(title, ("sans-serif", 22));
    }
    let mut chart =
        builder.build_cartesian_2d(0.0..groups.len() as f64, 0.0..1.05f64).map_err(|e| err(&e))?;
    if text {
        let labels = groups.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(groups.len() * 2 + 1)
            .x_label_formatter(&move |x| {
                let i = x.floor() as usize;
                if (x - x.floor() - 0.5).abs() < 1e-6 && i < labels.len() {
                    labels[i].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("success rate")
            .draw()
            .map_err(|e| err(&e))?;
    }
    for (si, s) in series.iter().enumerate() {
        let colour = s.colour;
        let bars = s.values.iter().enumerate().filter_map(|(g, v)| {
            v.map(|v| {
                let x0 = g as f64 + 0.1 + 0.8 * si as f64 / n;
                let x1 = x0 + 0.8 / n * 0.9;
                Rectangle::new([(x0, 0.0), (x1, v.max(0.005))], colour.filled())
            })
        });
        let drawn = chart.draw_series(bars).map_err(|e| err(&e))?;
        if text {
            drawn.label(s.name.clone()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 14, y + 5)], colour.filled())
            });
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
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
