//! Contact sheets: a PNG of every view over time with boxes and labels, for a human to check.

use std::path::Path;

use image::ImageEncoder;
use mvsa_domain::{Dataset, DatasetError, RgbdFrame, StepRecord};

use crate::font;

/// Contact sheet layout.
#[derive(Debug, Clone, PartialEq)]
pub struct PreviewConfig {
    /// Episode index within the dataset.
    pub episode: usize,
    /// Number of rows (time steps, evenly spaced over the episode).
    pub rows: usize,
    /// Draw the depth image beside each RGB view.
    pub depth: bool,
    /// Draw the label boxes.
    pub boxes: bool,
}

impl Default for PreviewConfig {
    fn default() -> Self {
        PreviewConfig {
            episode: 0,
            rows: 8,
            depth: true,
            boxes: true,
        }
    }
}

/// Why a preview could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("episode {episode} does not exist (the dataset has {episodes})")]
    NoEpisode { episode: usize, episodes: usize },
    #[error("cannot write the contact sheet: {source}: {path}")]
    Write {
        path: String,
        #[source]
        source: image::ImageError,
    },
}

struct Canvas {
    w: u32,
    h: u32,
    px: Vec<u8>,
}

impl Canvas {
    fn blit(
        &mut self,
        x0: u32,
        y0: u32,
        w: u32,
        h: u32,
        scale: u32,
        get: impl Fn(u32, u32) -> [u8; 3],
    ) {
        for y in 0..h / scale {
            for x in 0..w / scale {
                let (cx, cy) = (x0 + x, y0 + y);
                if cx < self.w && cy < self.h {
                    let o = ((cy * self.w + cx) * 3) as usize;
                    self.px[o..o + 3].copy_from_slice(&get(x * scale, y * scale));
                }
            }
        }
    }

    fn rect(&mut self, x0: u32, y0: u32, x1: u32, y1: u32, c: [u8; 3]) {
        let mut put = |x: u32, y: u32| {
            if x < self.w && y < self.h {
                let o = ((y * self.w + x) * 3) as usize;
                self.px[o..o + 3].copy_from_slice(&c);
            }
        };
        for x in x0..=x1 {
            put(x, y0);
            put(x, y1);
        }
        for y in y0..=y1 {
            put(x0, y);
            put(x1, y);
        }
    }
}

fn depth_color(d: u16, units: u32) -> [u8; 3] {
    if d == 0 {
        return [0, 0, 40];
    }
    let m = f32::from(d) / units as f32;
    let v = (255.0 * (1.0 - (m / 8.0).min(1.0))) as u8;
    [v, v, v]
}

fn box_color(class: &str) -> [u8; 3] {
    match class {
        "hand" => [0, 255, 255],
        "onion_blemished" => [255, 0, 0],
        "onion_unblemished" => [0, 255, 0],
        _ => [255, 255, 0],
    }
}

fn label_line(rec: &StepRecord, episode: &str) -> Vec<String> {
    let mut lines = vec![format!(
        "{episode} step {} t={:.1}s",
        rec.step,
        rec.t_ns as f64 * 1e-9
    )];
    for e in &rec.experts {
        let state: Vec<String> = e.state.iter().map(|(k, v)| format!("{k}={v}")).collect();
        lines.push(format!(
            "{}: {} action={}",
            e.name,
            state.join(" "),
            e.action.as_deref().unwrap_or("-")
        ));
    }
    lines
}

/// Writes a contact sheet of one episode: rows = time steps, columns = views (RGB, then depth).
pub fn contact_sheet(ds: &Dataset, out: &Path, cfg: &PreviewConfig) -> Result<(), PreviewError> {
    let ep = ds
        .episodes()
        .get(cfg.episode)
        .ok_or(PreviewError::NoEpisode {
            episode: cfg.episode,
            episodes: ds.episodes().len(),
        })?;
    let cams = &ds.meta().cameras;
    let scale = cams
        .iter()
        .map(|c| c.width.div_ceil(320))
        .max()
        .unwrap_or(1)
        .max(1);
    let cell_w: Vec<u32> = cams.iter().map(|c| c.width / scale).collect();
    let cell_h = cams.iter().map(|c| c.height / scale).max().unwrap_or(1);
    let per_view = if cfg.depth { 2 } else { 1 };
    let gap = 2u32;
    let grid_w: u32 = cell_w.iter().map(|w| (w + gap) * per_view).sum::<u32>() + gap;
    let text_lines = 1 + ds.spec().experts.names.len() as u32;
    let text_h = text_lines * font::LINE + 2;
    let head_h = font::LINE + 4;
    let text_w = (80 * font::ADVANCE).min(grid_w.max(60 * font::ADVANCE));
    let sheet_w = grid_w.max(text_w);
    let rows = cfg.rows.clamp(1, ep.steps.len().max(1));
    let row_h = text_h + cell_h + gap;
    let mut canvas = Canvas {
        w: sheet_w,
        h: head_h + rows as u32 * row_h,
        px: vec![24; (sheet_w * (head_h + rows as u32 * row_h) * 3) as usize],
    };
    // Header: view names.
    let mut x = gap;
    for (c, w) in cams.iter().zip(&cell_w) {
        font::draw_text(
            &mut canvas.px,
            canvas.w,
            canvas.h,
            x,
            2,
            &c.view,
            [255, 220, 120],
        );
        if cfg.depth {
            font::draw_text(
                &mut canvas.px,
                canvas.w,
                canvas.h,
                x + w + gap,
                2,
                &format!("{} depth", c.view),
                [160, 160, 200],
            );
        }
        x += (w + gap) * per_view;
    }
    let n = ep.steps.len();
    for r in 0..rows {
        let s = if rows == 1 {
            0
        } else {
            r * (n.saturating_sub(1)) / (rows - 1)
        };
        let Some(rec) = ep.steps.get(s) else { break };
        let y0 = head_h + r as u32 * row_h;
        for (li, line) in label_line(rec, &ep.id).iter().enumerate() {
            font::draw_text(
                &mut canvas.px,
                canvas.w,
                canvas.h,
                gap,
                y0 + 1 + li as u32 * font::LINE,
                line,
                [235, 235, 235],
            );
        }
        let yi = y0 + text_h;
        let mut x = gap;
        for (ci, cam) in cams.iter().enumerate() {
            let cs = rec.cameras.get(&cam.camera);
            let entry = cs.and_then(|c| c.frame).and_then(|seq| ep.frame(ci, seq));
            let frame: Option<RgbdFrame> = match entry {
                Some(e) => Some(ds.load_frame(e, ci)?),
                None => None,
            };
            match &frame {
                Some(f) => {
                    canvas.blit(x, yi, f.width, f.height, scale, |px, py| f.rgb_at(px, py));
                    if cfg.boxes
                        && let Some(cs) = cs
                    {
                        for b in &cs.boxes {
                            canvas.rect(
                                x + b.x0 / scale,
                                yi + b.y0 / scale,
                                x + (b.x1.saturating_sub(1)) / scale,
                                yi + (b.y1.saturating_sub(1)) / scale,
                                box_color(&b.class),
                            );
                        }
                    }
                    if cfg.depth {
                        let dx = x + cell_w[ci] + gap;
                        canvas.blit(dx, yi, f.width, f.height, scale, |px, py| {
                            depth_color(f.depth[(py * f.width + px) as usize], f.depth_units_per_m)
                        });
                    }
                }
                None => {
                    font::draw_text(
                        &mut canvas.px,
                        canvas.w,
                        canvas.h,
                        x + 4,
                        yi + 4,
                        "no frame",
                        [255, 80, 80],
                    );
                }
            }
            if let Some(cs) = cs {
                let mut tags = Vec::new();
                if cs.flags.get("occluder") == Some(&true) {
                    tags.push("occ");
                }
                if cs.flags.get("eef_visible") == Some(&false) {
                    tags.push("eef hidden");
                }
                if cs.flags.get("blemish_visible") == Some(&true) {
                    tags.push("blemish");
                }
                font::draw_text(
                    &mut canvas.px,
                    canvas.w,
                    canvas.h,
                    x + 2,
                    yi + cell_h.saturating_sub(9),
                    &tags.join(" "),
                    [255, 255, 0],
                );
            }
            x += (cell_w[ci] + gap) * per_view;
        }
    }
    let file = std::fs::File::create(out).map_err(|e| PreviewError::Write {
        path: out.display().to_string(),
        source: image::ImageError::IoError(e),
    })?;
    image::codecs::png::PngEncoder::new(std::io::BufWriter::new(file))
        .write_image(
            &canvas.px,
            canvas.w,
            canvas.h,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|source| PreviewError::Write {
            path: out.display().to_string(),
            source,
        })
}
