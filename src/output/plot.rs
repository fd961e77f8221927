//! Figures of a results file, as SVG and PNG: the macroscopic stress ⟨σ⟩ over the increments, the
//! force network of an increment (as in Fig. 8 and 10 of Andrade & Avila 2011), principal stress
//! crosses of the grains, and histograms of the grain misfit and of the normalised normal force.
//!
//! Every figure is first built as a small scene (lines, rectangles, circles, text) in pixel
//! coordinates, then written twice: as SVG text (each drawn contact is one `<line
//! class="contact">`, so a reader or a test can count them) and as PNG through `plotters`' bitmap
//! backend. Text in the PNG is rasterised with `ab_glyph` from a TrueType font found on the system
//! (`GRAINFORCE_FONT`, else DejaVu Sans or Liberation Sans in the usual places); without one the
//! PNG has no text and [`PlotOutput::notes`] says so — the SVG always has its text.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::output::atomic::{finish_atomic, write_atomic, WriteError};
use crate::output::netcdf::{status, GrainRecord, IncrementRecord, ResultsFile};
use crate::tensor::{Mat3, Vec3};

/// What to plot and how.
#[derive(Debug, Clone, Default)]
pub struct PlotOptions {
    /// The increment of the force-network, principal-stress and histogram figures; `None`: the
    /// last increment with status ok (else the last one).
    pub increment: Option<i64>,
    /// The two axes (0 = x, 1 = y, 2 = z) of the plane the network is drawn in; `None`: x–y in
    /// 2D, x–z in 3D.
    pub axes: Option<(usize, usize)>,
    /// In 3D, draw only the grains whose centroid lies within ±`slab`/2 (m) of the mid-plane
    /// along the third axis (the middle of the centroids' range), and the contacts between them;
    /// `None`: project every grain onto the plane.
    pub slab: Option<f64>,
}

/// What [`plot_results`] wrote.
#[derive(Debug, Clone, Default)]
pub struct PlotOutput {
    /// Every file written (SVG and PNG of each figure).
    pub files: Vec<PathBuf>,
    /// The increment of the per-increment figures, if there was one to draw.
    pub increment: Option<i64>,
    /// Contact segments drawn in the force-network figure (one `class="contact"` element each).
    pub contacts_drawn: usize,
    /// Things a user should know (no font for PNG text, increments left out, …).
    pub notes: Vec<String>,
}

/// An error while plotting.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The requested increment is not in the file.
    #[error("{}: no increment {id} (the file has {available})", path.display())]
    NoIncrement {
        /// The results file.
        path: PathBuf,
        /// The increment asked for.
        id: i64,
        /// The ids the file has, as text.
        available: String,
    },
    /// The projection axes or slab do not fit the file.
    #[error("{}: {message}", path.display())]
    Projection {
        /// The results file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The output directory could not be created.
    #[error("cannot create the output directory {}: {source}", path.display())]
    Dir {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A PNG could not be rendered or encoded.
    #[error("cannot write {}: {message}", path.display())]
    Png {
        /// The PNG file.
        path: PathBuf,
        /// The backend's message.
        message: String,
    },
    /// An SVG or PNG could not be moved into place.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Writes every figure of `results` (read from `source`, named in errors) into `out_dir` (created
/// if needed), each as `NAME.svg` and `NAME.png`:
/// - `macro_stress`: every component of ⟨σ⟩ reconstructed (Eq. 12), measured (Eq. 11) and applied,
///   against the applied load if the file has one, else the applied axial stress (the diagonal
///   component of largest magnitude), else the increment id;
/// - `network_ID`: contacts as segments between the centroids of grain_a and grain_b (boundary
///   contacts: from the centroid to the contact point), width ∝ |fn| and colour by fn, flagged
///   grains circled;
/// - `principal_ID`: per grain, the principal stresses of the in-plane block of the reconstructed
///   stress (Eq. 5) as a cross of two bars of length ∝ |σ_i|;
/// - `misfit_ID`: histogram of the grain misfit, with the threshold of the flag rule when the rule
///   states one (`… > 3 …`);
/// - `normal_force_ID`: histogram of fn / ⟨fn⟩ on a logarithmic count axis.
///
/// Increments whose status is not ok are left out of `macro_stress` where their values are NaN;
/// an increment with no solved forces still gets its figures, with the contacts drawn grey.
pub fn plot_results(
    results: &ResultsFile,
    source: &Path,
    out_dir: &Path,
    opts: &PlotOptions,
) -> Result<PlotOutput, PlotError> {
    std::fs::create_dir_all(out_dir).map_err(|e| PlotError::Dir {
        path: out_dir.to_path_buf(),
        source: e,
    })?;
    let mut out = PlotOutput::default();
    let axes = resolve_axes(results, source, opts)?;
    if let Some(s) = opts.slab {
        if !(s.is_finite() && s > 0.0) {
            return Err(PlotError::Projection {
                path: source.to_path_buf(),
                message: format!("the slab thickness must be a positive length, found {s} m"),
            });
        }
    }
    if opts.slab.is_some() && results.dim == 2 {
        out.notes.push("--slab applies to 3D results only: the 2D network is drawn whole".into());
    }
    let inc = match opts.increment {
        Some(id) => Some(results.increment(id).ok_or_else(|| PlotError::NoIncrement {
            path: source.to_path_buf(),
            id,
            available: available_ids(results),
        })?),
        None => default_increment(results),
    };

    let fig = macro_figure(results, &mut out.notes);
    save(&fig, out_dir, "macro_stress", &mut out)?;

    match inc {
        None => out
            .notes
            .push("the file has no increment: only the macro-stress figure was drawn".into()),
        Some(inc) => {
            out.increment = Some(inc.id);
            let proj = Proj {
                axes,
                slab: if results.dim == 3 { opts.slab } else { None },
            };
            let (fig, n) = network_figure(results, inc, &proj, &mut out.notes);
            out.contacts_drawn = n;
            save(&fig, out_dir, &format!("network_{}", inc.id), &mut out)?;
            let fig = principal_figure(results, inc, &proj);
            save(&fig, out_dir, &format!("principal_{}", inc.id), &mut out)?;
            let fig = misfit_figure(results, inc);
            save(&fig, out_dir, &format!("misfit_{}", inc.id), &mut out)?;
            let fig = normal_force_figure(inc);
            save(&fig, out_dir, &format!("normal_force_{}", inc.id), &mut out)?;
        }
    }
    if font().is_none() {
        out.notes.push(
            "no TrueType font found (set GRAINFORCE_FONT to a .ttf file): the PNG files have no text; the SVG files do"
                .into(),
        );
    }
    Ok(out)
}

fn available_ids(results: &ResultsFile) -> String {
    let ids = results.increment_ids();
    if ids.is_empty() {
        "no increment".into()
    } else {
        format!(
            "increments {}",
            ids.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}

/// The last increment with status ok, else the last one.
fn default_increment(results: &ResultsFile) -> Option<&IncrementRecord> {
    results
        .increments
        .iter()
        .rev()
        .find(|i| i.status == status::OK)
        .or(results.increments.last())
}

fn resolve_axes(
    results: &ResultsFile,
    source: &Path,
    opts: &PlotOptions,
) -> Result<(usize, usize), PlotError> {
    let axes = opts
        .axes
        .unwrap_or(if results.dim == 3 { (0, 2) } else { (0, 1) });
    let (a, b) = axes;
    if a == b || a >= results.dim || b >= results.dim {
        return Err(PlotError::Projection {
            path: source.to_path_buf(),
            message: format!(
                "cannot draw the plane of axes {}{} in a {}D results file (choose two different axes among {})",
                axis_name(a),
                axis_name(b),
                results.dim,
                if results.dim == 3 { "x, y, z" } else { "x, y" }
            ),
        });
    }
    Ok(axes)
}

/// Parses `xz`, `yx`, … into a pair of axis indices.
pub fn parse_axes(s: &str) -> Option<(usize, usize)> {
    let idx = |c: char| match c.to_ascii_lowercase() {
        'x' => Some(0),
        'y' => Some(1),
        'z' => Some(2),
        _ => None,
    };
    let cs: Vec<char> = s.trim().chars().collect();
    if cs.len() != 2 {
        return None;
    }
    let (a, b) = (idx(cs[0])?, idx(cs[1])?);
    (a != b).then_some((a, b))
}

fn axis_name(k: usize) -> &'static str {
    ["x", "y", "z"].get(k).copied().unwrap_or("?")
}

fn save(fig: &Figure, dir: &Path, name: &str, out: &mut PlotOutput) -> Result<(), PlotError> {
    let svg = dir.join(format!("{name}.svg"));
    let text = fig.to_svg();
    write_atomic(&svg, |w| w.write_all(text.as_bytes()))?;
    out.files.push(svg);
    let png = dir.join(format!("{name}.png"));
    fig.write_png(&png)?;
    out.files.push(png);
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The scene and its two renderings.

#[derive(Debug, Clone, Copy, PartialEq)]
struct Rgb(u8, u8, u8);

const BLACK: Rgb = Rgb(0, 0, 0);
const GREY: Rgb = Rgb(150, 150, 150);
const LIGHT: Rgb = Rgb(225, 225, 225);
const RED: Rgb = Rgb(214, 39, 40);
const BLUE: Rgb = Rgb(31, 119, 180);
const ORANGE: Rgb = Rgb(255, 127, 14);

impl Rgb {
    fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.0, self.1, self.2)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Anchor {
    Start,
    Middle,
    End,
}

/// Dash patterns (on, off), px.
const DASHED: (f64, f64) = (6.0, 4.0);
const DOTTED: (f64, f64) = (2.0, 3.0);

#[derive(Debug, Clone)]
enum Item {
    Line {
        a: (f64, f64),
        b: (f64, f64),
        width: f64,
        color: Rgb,
        /// Dash pattern (on, off) in px; `None`: solid.
        dash: Option<(f64, f64)>,
        class: Option<&'static str>,
        title: Option<String>,
    },
    Rect {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Option<Rgb>,
        stroke: Option<(Rgb, f64)>,
        class: Option<&'static str>,
    },
    Circle {
        c: (f64, f64),
        r: f64,
        fill: Option<Rgb>,
        stroke: Option<(Rgb, f64)>,
        class: Option<&'static str>,
        title: Option<String>,
    },
    Text {
        pos: (f64, f64),
        size: f64,
        anchor: Anchor,
        vertical: bool,
        color: Rgb,
        text: String,
    },
}

/// A figure: a white canvas of `width × height` pixels and what is drawn on it, in order.
#[derive(Debug, Clone)]
struct Figure {
    width: u32,
    height: u32,
    items: Vec<Item>,
}

impl Figure {
    fn new(width: u32, height: u32) -> Self {
        Figure {
            width,
            height,
            items: Vec::new(),
        }
    }
    fn line(&mut self, a: (f64, f64), b: (f64, f64), width: f64, color: Rgb) {
        self.items.push(Item::Line {
            a,
            b,
            width,
            color,
            dash: None,
            class: None,
            title: None,
        });
    }
    fn patterned(&mut self, a: (f64, f64), b: (f64, f64), width: f64, color: Rgb, dash: (f64, f64)) {
        self.items.push(Item::Line {
            a,
            b,
            width,
            color,
            dash: Some(dash),
            class: None,
            title: None,
        });
    }
    fn text(&mut self, pos: (f64, f64), size: f64, anchor: Anchor, text: impl Into<String>) {
        self.items.push(Item::Text {
            pos,
            size,
            anchor,
            vertical: false,
            color: BLACK,
            text: text.into(),
        });
    }
    fn vtext(&mut self, pos: (f64, f64), size: f64, text: impl Into<String>) {
        self.items.push(Item::Text {
            pos,
            size,
            anchor: Anchor::Middle,
            vertical: true,
            color: BLACK,
            text: text.into(),
        });
    }
    fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, fill: Option<Rgb>, stroke: Option<(Rgb, f64)>) {
        self.items.push(Item::Rect {
            x,
            y,
            w,
            h,
            fill,
            stroke,
            class: None,
        });
    }
    fn count_class(&self, class: &str) -> usize {
        self.items
            .iter()
            .filter(|i| match i {
                Item::Line { class: c, .. }
                | Item::Rect { class: c, .. }
                | Item::Circle { class: c, .. } => *c == Some(class),
                Item::Text { .. } => false,
            })
            .count()
    }

    fn to_svg(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, Liberation Sans, Arial, Helvetica, sans-serif">"#,
            w = self.width,
            h = self.height
        );
        let _ = writeln!(s, r#"<rect x="0" y="0" width="{}" height="{}" fill="white"/>"#, self.width, self.height);
        let cls = |c: &Option<&str>| c.map(|c| format!(r#" class="{c}""#)).unwrap_or_default();
        let paint = |p: Option<Rgb>| p.map(|c| c.hex()).unwrap_or_else(|| "none".into());
        let stroke = |st: Option<(Rgb, f64)>| match st {
            Some((c, w)) => format!(r#" stroke="{}" stroke-width="{}""#, c.hex(), num(w)),
            None => String::new(),
        };
        let title = |t: &Option<String>| match t {
            Some(t) => format!("<title>{}</title>", esc(t)),
            None => String::new(),
        };
        for it in &self.items {
            match it {
                Item::Line { a, b, width, color, dash, class, title: t } => {
                    let d = dash.map(|(on, off)| format!(r#" stroke-dasharray="{on} {off}""#)).unwrap_or_default();
                    let body = title(t);
                    let _ = write!(
                        s,
                        r#"<line{} x1="{}" y1="{}" x2="{}" y2="{}" stroke="{}" stroke-width="{}" stroke-linecap="round"{d}"#,
                        cls(class),
                        num(a.0),
                        num(a.1),
                        num(b.0),
                        num(b.1),
                        color.hex(),
                        num(*width)
                    );
                    if body.is_empty() {
                        s.push_str("/>\n");
                    } else {
                        let _ = writeln!(s, ">{body}</line>");
                    }
                }
                Item::Rect { x, y, w, h, fill, stroke: st, class } => {
                    let _ = writeln!(
                        s,
                        r#"<rect{} x="{}" y="{}" width="{}" height="{}" fill="{}"{}/>"#,
                        cls(class),
                        num(*x),
                        num(*y),
                        num(*w),
                        num(*h),
                        paint(*fill),
                        stroke(*st)
                    );
                }
                Item::Circle { c, r, fill, stroke: st, class, title: t } => {
                    let body = title(t);
                    let _ = write!(
                        s,
                        r#"<circle{} cx="{}" cy="{}" r="{}" fill="{}"{}"#,
                        cls(class),
                        num(c.0),
                        num(c.1),
                        num(*r),
                        paint(*fill),
                        stroke(*st)
                    );
                    if body.is_empty() {
                        s.push_str("/>\n");
                    } else {
                        let _ = writeln!(s, ">{body}</circle>");
                    }
                }
                Item::Text { pos, size, anchor, vertical, color, text } => {
                    let a = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    let rot = if *vertical {
                        format!(r#" transform="rotate(-90 {} {})""#, num(pos.0), num(pos.1))
                    } else {
                        String::new()
                    };
                    let _ = writeln!(
                        s,
                        r#"<text x="{}" y="{}" font-size="{}" text-anchor="{a}" fill="{}"{rot}>{}</text>"#,
                        num(pos.0),
                        num(pos.1),
                        num(*size),
                        color.hex(),
                        esc(text)
                    );
                }
            }
        }
        s.push_str("</svg>\n");
        s
    }

    /// Renders with `plotters`' bitmap backend into a temporary `.png` beside `path` (the encoder
    /// picks the format from the extension), then moves it into place.
    fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let tmp = dir.join(format!(".{name}.{}.tmp.png", std::process::id()));
        match self.render_png(&tmp) {
            Ok(()) => Ok(finish_atomic(&tmp, path)?),
            Err(message) => {
                let _ = std::fs::remove_file(&tmp);
                Err(PlotError::Png {
                    path: path.to_path_buf(),
                    message,
                })
            }
        }
    }

    fn render_png(&self, tmp: &Path) -> Result<(), String> {
        use plotters::backend::{BitMapBackend, DrawingBackend};
        use plotters::style::{Color, RGBAColor, RGBColor, ShapeStyle};
        let mut be = BitMapBackend::new(tmp, (self.width, self.height));
        fn e<E: std::fmt::Display>(e: E) -> String {
            e.to_string()
        }
        let style = |c: Rgb, w: f64| ShapeStyle {
            color: RGBColor(c.0, c.1, c.2).to_rgba(),
            filled: false,
            stroke_width: w.round().max(1.0) as u32,
        };
        let fill = |c: Rgb| ShapeStyle {
            color: RGBColor(c.0, c.1, c.2).to_rgba(),
            filled: true,
            stroke_width: 1,
        };
        let p = |q: (f64, f64)| (q.0.round() as i32, q.1.round() as i32);
        be.draw_rect((0, 0), (self.width as i32, self.height as i32), &fill(Rgb(255, 255, 255)), true)
            .map_err(e)?;
        for it in &self.items {
            match it {
                Item::Line { a, b, width, color, dash, .. } => {
                    let st = style(*color, *width);
                    if let Some((on, off)) = *dash {
                        for (u, v) in dash_pieces(*a, *b, on, off) {
                            be.draw_line(p(u), p(v), &st).map_err(e)?;
                        }
                    } else {
                        be.draw_line(p(*a), p(*b), &st).map_err(e)?;
                    }
                }
                Item::Rect { x, y, w, h, fill: f, stroke, .. } => {
                    let (ul, br) = (p((*x, *y)), p((x + w, y + h)));
                    if let Some(c) = f {
                        be.draw_rect(ul, br, &fill(*c), true).map_err(e)?;
                    }
                    if let Some((c, w)) = stroke {
                        be.draw_rect(ul, br, &style(*c, *w), false).map_err(e)?;
                    }
                }
                Item::Circle { c, r, fill: f, stroke, .. } => {
                    let r = r.round().max(1.0) as u32;
                    if let Some(col) = f {
                        be.draw_circle(p(*c), r, &fill(*col), true).map_err(e)?;
                    }
                    if let Some((col, w)) = stroke {
                        be.draw_circle(p(*c), r, &style(*col, *w), false).map_err(e)?;
                    }
                }
                Item::Text { pos, size, anchor, vertical, color, text } => {
                    if let Some(font) = font() {
                        let mut err = None;
                        raster_text(font, text, *pos, *size, *anchor, *vertical, |x, y, cov| {
                            if err.is_none() {
                                if let Err(x) = be.draw_pixel(
                                    (x, y),
                                    RGBAColor(color.0, color.1, color.2, cov.clamp(0.0, 1.0)).to_backend_color(),
                                ) {
                                    err = Some(x.to_string());
                                }
                            }
                        });
                        if let Some(m) = err {
                            return Err(m);
                        }
                    }
                }
            }
        }
        be.present().map_err(e)?;
        Ok(())
    }
}

/// The on-pieces of a dashed segment from `a` to `b` (`on` px drawn, `off` px skipped).
fn dash_pieces(a: (f64, f64), b: (f64, f64), on: f64, off: f64) -> Vec<((f64, f64), (f64, f64))> {
    let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
    if len == 0.0 || !len.is_finite() {
        return vec![(a, b)];
    }
    let at = |t: f64| (a.0 + (b.0 - a.0) * t / len, a.1 + (b.1 - a.1) * t / len);
    let mut out = Vec::new();
    let mut t = 0.0;
    while t < len {
        out.push((at(t), at((t + on).min(len))));
        t += on + off;
    }
    out
}

/// The first TrueType font that loads: `GRAINFORCE_FONT`, then DejaVu Sans or Liberation Sans
/// where Linux distributions, macOS and Windows put them.
fn font() -> Option<&'static ab_glyph::FontVec> {
    static FONT: OnceLock<Option<ab_glyph::FontVec>> = OnceLock::new();
    FONT.get_or_init(|| {
        let mut candidates: Vec<PathBuf> = std::env::var_os("GRAINFORCE_FONT").map(PathBuf::from).into_iter().collect();
        candidates.extend(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
                "/usr/local/share/fonts/DejaVuSans.ttf",
                "/Library/Fonts/Arial.ttf",
                "/System/Library/Fonts/Supplemental/Arial.ttf",
                "C:\\Windows\\Fonts\\arial.ttf",
            ]
            .iter()
            .map(PathBuf::from),
        );
        candidates
            .iter()
            .find_map(|p| std::fs::read(p).ok().and_then(|b| ab_glyph::FontVec::try_from_vec(b).ok()))
    })
    .as_ref()
}

/// Rasterises `text` with its baseline through `pos` (px), `size` the em size in px as in SVG's
/// `font-size`; `vertical` turns it 90° anticlockwise (reading upwards) about `pos`. `plot` gets
/// each pixel and its coverage in [0, 1].
fn raster_text(
    font: &ab_glyph::FontVec,
    text: &str,
    pos: (f64, f64),
    size: f64,
    anchor: Anchor,
    vertical: bool,
    mut plot: impl FnMut(i32, i32, f64),
) {
    use ab_glyph::{point, Font, ScaleFont};
    // pt_to_px_scale takes points at 96 dpi: an em of `size` px is 0.75·size pt.
    let Some(scale) = font.pt_to_px_scale(size as f32 * 0.75) else { return };
    let sf = font.as_scaled(scale);
    let mut x = 0.0f32;
    let mut prev = None;
    let mut glyphs = Vec::new();
    for ch in text.chars() {
        let id = sf.glyph_id(ch);
        if let Some(p) = prev {
            x += sf.kern(p, id);
        }
        glyphs.push(id.with_scale_and_position(scale, point(x, 0.0)));
        x += sf.h_advance(id);
        prev = Some(id);
    }
    let shift = match anchor {
        Anchor::Start => 0.0,
        Anchor::Middle => -x / 2.0,
        Anchor::End => -x,
    };
    for g in glyphs {
        if let Some(og) = font.outline_glyph(g) {
            let bb = og.px_bounds();
            og.draw(|gx, gy, c| {
                let tx = (bb.min.x + gx as f32 + shift) as f64;
                let ty = (bb.min.y + gy as f32) as f64;
                let (px, py) = if vertical { (pos.0 + ty, pos.1 - tx) } else { (pos.0 + tx, pos.1 + ty) };
                plot(px.round() as i32, py.round() as i32, c as f64);
            });
        }
    }
}

fn num(v: f64) -> String {
    let r = (v * 100.0).round() / 100.0;
    if r == r.trunc() {
        format!("{}", r as i64)
    } else {
        format!("{r}")
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

// ---------------------------------------------------------------------------------------------
// Axes, ticks, units and colours.

/// A plotting frame: the pixel box `(x0, y0, w, h)` and the data ranges it shows.
#[derive(Debug, Clone, Copy)]
struct Frame {
    x0: f64,
    y0: f64,
    w: f64,
    h: f64,
    xr: (f64, f64),
    yr: (f64, f64),
    ylog: bool,
}

impl Frame {
    fn px(&self, x: f64) -> f64 {
        self.x0 + (x - self.xr.0) / (self.xr.1 - self.xr.0) * self.w
    }
    fn py(&self, y: f64) -> f64 {
        let (a, b, v) = if self.ylog {
            (self.yr.0.log10(), self.yr.1.log10(), y.log10())
        } else {
            (self.yr.0, self.yr.1, y)
        };
        self.y0 + self.h - (v - a) / (b - a) * self.h
    }
    fn at(&self, x: f64, y: f64) -> (f64, f64) {
        (self.px(x), self.py(y))
    }
}

/// Ticks at multiples of 1, 2 or 5 × 10^k inside `[lo, hi]`, about `target` of them, and their
/// spacing.
fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return (vec![lo], 1.0);
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw * 0.999)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    let ticks = (first..=last).map(|k| k as f64 * step).map(|v| if v.abs() < step * 1e-9 { 0.0 } else { v }).collect();
    (ticks, step)
}

/// `[lo, hi]` widened by 5 % on each side (or to ±1 about a single value) so that points do not
/// sit on the frame.
fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(lo.abs()) {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        return (lo - d, hi + d);
    }
    let d = 0.05 * (hi - lo);
    (lo - d, hi + d)
}

/// A tick label for `v` on ticks spaced `step` apart.
fn tick_label(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1e5 || step < 1e-3 {
        let s = format!("{v:.2e}");
        // 1.50e3 → 1.5e3
        if let Some((m, e)) = s.split_once('e') {
            let m = m.trim_end_matches('0').trim_end_matches('.');
            return format!("{m}e{e}");
        }
        return s;
    }
    let d = if step >= 1.0 { 0 } else { (-step.log10()).ceil() as usize };
    format!("{v:.d$}")
}

/// `v` with 4 significant digits (for values quoted in titles and legends).
fn sig(v: f64) -> String {
    if !v.is_finite() {
        return "n/a".into();
    }
    if v == 0.0 {
        return "0".into();
    }
    // The exponent after rounding to 4 digits (99.99996 is 100.0, not 100.00).
    let e = format!("{v:.3e}");
    let exp: i32 = e.split_once('e').and_then(|(_, x)| x.parse().ok()).unwrap_or(0);
    if !(-3..5).contains(&exp) {
        return tick_label(v, 1e-9);
    }
    let d = (3 - exp).max(0) as usize;
    format!("{v:.d$}")
}

/// The SI prefix for values of magnitude up to `maxabs`: the divisor and the prefixed unit,
/// e.g. (1e3, "kPa") for 2.5e4 Pa.
fn si_scale(maxabs: f64, unit: &str) -> (f64, String) {
    if !(maxabs.is_finite() && maxabs > 0.0) {
        return (1.0, unit.to_string());
    }
    let prefixes = [(1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n")];
    let (f, p) = prefixes.iter().find(|(f, _)| maxabs >= *f * 0.9999).copied().unwrap_or((1e-9, "n"));
    (f, format!("{p}{unit}"))
}

/// The SI prefix for values of magnitude up to `maxabs` (used by the report too).
pub(crate) fn si_scale_pub(maxabs: f64, unit: &str) -> (f64, String) {
    si_scale(maxabs, unit)
}

/// Draws the frame, the grid, the tick labels, the axis labels and the title (above the frame).
fn draw_axes(fig: &mut Figure, f: &Frame, xlabel: &str, ylabel: &str, title: &str) {
    let (xt, xs) = nice_ticks(f.xr.0, f.xr.1, 6);
    for &t in &xt {
        let x = f.px(t);
        fig.line((x, f.y0), (x, f.y0 + f.h), 1.0, LIGHT);
        fig.line((x, f.y0 + f.h), (x, f.y0 + f.h + 5.0), 1.0, BLACK);
        fig.text((x, f.y0 + f.h + 18.0), 12.0, Anchor::Middle, tick_label(t, xs));
    }
    if f.ylog {
        let (a, b) = (f.yr.0.log10().ceil() as i32, f.yr.1.log10().floor() as i32);
        for k in a..=b {
            let v = 10f64.powi(k);
            let y = f.py(v);
            fig.line((f.x0, y), (f.x0 + f.w, y), 1.0, LIGHT);
            fig.line((f.x0 - 5.0, y), (f.x0, y), 1.0, BLACK);
            fig.text((f.x0 - 8.0, y + 4.0), 12.0, Anchor::End, tick_label(v, 1.0));
        }
    } else {
        let (yt, ys) = nice_ticks(f.yr.0, f.yr.1, 6);
        for &t in &yt {
            let y = f.py(t);
            fig.line((f.x0, y), (f.x0 + f.w, y), 1.0, LIGHT);
            fig.line((f.x0 - 5.0, y), (f.x0, y), 1.0, BLACK);
            fig.text((f.x0 - 8.0, y + 4.0), 12.0, Anchor::End, tick_label(t, ys));
        }
    }
    fig.rect(f.x0, f.y0, f.w, f.h, None, Some((BLACK, 1.0)));
    fig.text((f.x0 + f.w / 2.0, f.y0 + f.h + 38.0), 14.0, Anchor::Middle, xlabel);
    fig.vtext((f.x0 - 58.0, f.y0 + f.h / 2.0), 14.0, ylabel);
    fig.text((f.x0 + f.w / 2.0, f.y0 - 10.0), 15.0, Anchor::Middle, title);
}

/// Viridis, interpolated linearly between five of its colours; `t` in [0, 1].
fn colormap(t: f64) -> Rgb {
    const C: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let s = t * 4.0;
    let k = (s.floor() as usize).min(3);
    let u = s - k as f64;
    let (a, b) = (C[k], C[k + 1]);
    let m = |x: f64, y: f64| (x + (y - x) * u).round() as u8;
    Rgb(m(a.0, b.0), m(a.1, b.1), m(a.2, b.2))
}

fn status_word(results: &ResultsFile, code: i32) -> String {
    results
        .meta
        .status_meanings
        .iter()
        .find(|(c, _)| *c == code)
        .map(|(_, m)| m.clone())
        .unwrap_or_else(|| format!("status {code}"))
}

// ---------------------------------------------------------------------------------------------
// ⟨σ⟩ over the increments.

/// The stored components of a `dim`-dimensional symmetric tensor, in Voigt order.
fn components(dim: usize) -> Vec<(usize, usize, &'static str)> {
    if dim == 2 {
        vec![(0, 0, "xx"), (1, 1, "yy"), (0, 1, "xy")]
    } else {
        vec![(0, 0, "xx"), (1, 1, "yy"), (2, 2, "zz"), (1, 2, "yz"), (0, 2, "xz"), (0, 1, "xy")]
    }
}

/// The x axis of the macro-stress figure: label, unit divisor and one value per increment.
fn load_axis(results: &ResultsFile) -> (String, Vec<f64>) {
    let incs = &results.increments;
    if incs.iter().any(|i| i.applied_load.is_some_and(f64::is_finite)) {
        let v: Vec<f64> = incs.iter().map(|i| i.applied_load.unwrap_or(f64::NAN)).collect();
        let (f, u) = si_scale(max_abs(&v), "N");
        return (format!("applied load ({u})"), v.iter().map(|x| x / f).collect());
    }
    // The axial direction: the diagonal component of the applied stress of largest magnitude.
    let mut best: Option<(usize, f64)> = None;
    for i in incs {
        if let Some(a) = &i.macro_stress_applied {
            for k in 0..results.dim {
                let m = a[(k, k)].abs();
                if m.is_finite() && best.is_none_or(|(_, b)| m > b) {
                    best = Some((k, m));
                }
            }
        }
    }
    if let Some((k, _)) = best {
        let v: Vec<f64> = incs
            .iter()
            .map(|i| i.macro_stress_applied.map(|a| a[(k, k)]).unwrap_or(f64::NAN))
            .collect();
        let (f, u) = si_scale(max_abs(&v), "Pa");
        let n = axis_name(k);
        return (format!("applied axial stress σ{n}{n} ({u}, tension > 0)"), v.iter().map(|x| x / f).collect());
    }
    ("increment".into(), incs.iter().map(|i| i.id as f64).collect())
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().filter(|x| x.is_finite()).fold(0.0, |m, x| m.max(x.abs()))
}

fn finite_range(v: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    v.into_iter().filter(|x| x.is_finite()).fold(None, |r, x| match r {
        None => Some((x, x)),
        Some((a, b)) => Some((a.min(x), b.max(x))),
    })
}

fn macro_figure(results: &ResultsFile, notes: &mut Vec<String>) -> Figure {
    let comps = components(results.dim);
    let (pw, ph) = (330.0, 250.0);
    let (ml, mt, gapx, gapy) = (85.0, 95.0, 95.0, 95.0);
    let ncol = 3usize;
    let nrow = comps.len().div_ceil(ncol);
    let width = ml + ncol as f64 * pw + (ncol - 1) as f64 * gapx + 30.0;
    let height = mt + nrow as f64 * ph + (nrow - 1) as f64 * gapy + 60.0;
    let mut fig = Figure::new(width as u32, height as u32);
    let (xlabel, xs) = load_axis(results);
    let incs = &results.increments;
    let skipped: Vec<i64> = incs
        .iter()
        .filter(|i| i.status != status::OK && i.status != status::RANK_DEFICIENT)
        .map(|i| i.id)
        .collect();
    if !skipped.is_empty() {
        notes.push(format!(
            "macro stress: increments {} were not solved (status not ok) and are shown only where they have values",
            skipped.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
        ));
    }
    let series = |m: &dyn Fn(&IncrementRecord) -> Option<Mat3>, i: usize, j: usize| -> Vec<f64> {
        incs.iter().map(|r| m(r).map(|t| t[(i, j)]).unwrap_or(f64::NAN)).collect()
    };
    let rec = |r: &IncrementRecord| Some(r.macro_stress_reconstructed);
    let mea = |r: &IncrementRecord| Some(r.macro_stress_measured);
    let app = |r: &IncrementRecord| r.macro_stress_applied;
    // One stress unit for all panels.
    let all: Vec<f64> = comps
        .iter()
        .flat_map(|&(i, j, _)| {
            let mut v = series(&rec, i, j);
            v.extend(series(&mea, i, j));
            v.extend(series(&app, i, j));
            v
        })
        .collect();
    let (sf, su) = si_scale(max_abs(&all), "Pa");
    let campaign = if results.meta.campaign.is_empty() { String::new() } else { format!(", campaign {}", results.meta.campaign) };
    fig.text(
        (width / 2.0, 28.0),
        18.0,
        Anchor::Middle,
        format!(
            "Macroscopic stress ⟨σ⟩ over the increments ({} of {} solved){campaign}",
            incs.len() - skipped.len(),
            incs.len()
        ),
    );
    // Legend.
    // Solid, dashed and dotted: the three stay apart without their colours too.
    let legend = [
        (BLUE, None, "reconstructed from the forces (Eq. 12)"),
        (ORANGE, Some(DASHED), "measured, volume average of the grains (Eq. 11)"),
        (BLACK, Some(DOTTED), "applied (load cell / boundaries)"),
    ];
    let mut lx = ml;
    for (c, d, label) in legend {
        match d {
            Some(d) => fig.patterned((lx, 55.0), (lx + 30.0, 55.0), 2.0, c, d),
            None => fig.line((lx, 55.0), (lx + 30.0, 55.0), 2.0, c),
        }
        fig.text((lx + 36.0, 60.0), 13.0, Anchor::Start, label);
        lx += 36.0 + 7.2 * label.chars().count() as f64 + 30.0;
    }
    let xr = padded_range(finite_range(xs.iter().copied()));
    for (k, &(i, j, name)) in comps.iter().enumerate() {
        let (r, c) = (k / ncol, k % ncol);
        let ys = [series(&rec, i, j), series(&mea, i, j), series(&app, i, j)];
        let yr = padded_range(finite_range(ys.iter().flatten().map(|v| v / sf)));
        let f = Frame {
            x0: ml + c as f64 * (pw + gapx),
            y0: mt + r as f64 * (ph + gapy),
            w: pw,
            h: ph,
            xr,
            yr,
            ylog: false,
        };
        draw_axes(&mut fig, &f, &xlabel, &format!("⟨σ⟩{name} ({su})"), &format!("⟨σ⟩{name}"));
        for (si, (s, (color, dash, _))) in ys.iter().zip(legend).enumerate().rev() {
            let pts: Vec<Option<(f64, f64)>> = xs
                .iter()
                .zip(s)
                .map(|(&x, &y)| (x.is_finite() && y.is_finite()).then(|| f.at(x, y / sf)))
                .collect();
            for w in pts.windows(2) {
                if let (Some(a), Some(b)) = (w[0], w[1]) {
                    match dash {
                        Some(d) => fig.patterned(a, b, 2.0, color, d),
                        None => fig.line(a, b, 2.0, color),
                    }
                }
            }
            // Reconstructed: hollow and large; measured: filled; applied: small, so that
            // coinciding values stay visible.
            let (r, fill, stroke) = match si {
                0 => (5.5, None, Some((color, 2.0))),
                1 => (3.5, Some(color), None),
                _ => (2.0, Some(color), None),
            };
            for q in pts.iter().flatten() {
                fig.items.push(Item::Circle {
                    c: *q,
                    r,
                    fill,
                    stroke,
                    class: Some("point"),
                    title: None,
                });
            }
        }
        if ys.iter().flatten().all(|v| !v.is_finite()) {
            fig.text((f.x0 + f.w / 2.0, f.y0 + f.h / 2.0), 13.0, Anchor::Middle, "no values");
        }
    }
    fig
}

fn padded_range(r: Option<(f64, f64)>) -> (f64, f64) {
    match r {
        Some((a, b)) => padded(a, b),
        None => (0.0, 1.0),
    }
}

// ---------------------------------------------------------------------------------------------
// The force network and the principal stresses.

/// The plane of a network figure and the optional slab.
#[derive(Debug, Clone, Copy)]
struct Proj {
    axes: (usize, usize),
    slab: Option<f64>,
}

/// The geometry shared by the network and principal-stress figures: which grains are shown and
/// the frame that maps their plane onto the page with equal scales.
struct Plane<'a> {
    grains: HashMap<i64, &'a GrainRecord>,
    shown: HashMap<i64, bool>,
    frame: Frame,
    lf: f64,
    lu: String,
    desc: String,
    width: f64,
    height: f64,
}

fn plane<'a>(results: &ResultsFile, inc: &'a IncrementRecord, proj: &Proj) -> Plane<'a> {
    let (a, b) = proj.axes;
    let c = 3 - a - b;
    let grains: HashMap<i64, &GrainRecord> = inc.grains.iter().map(|g| (g.id, g)).collect();
    let mut shown = HashMap::new();
    let mut desc = if results.dim == 2 {
        "x–y plane".to_string()
    } else {
        format!("projection onto the {}–{} plane", axis_name(a), axis_name(b))
    };
    let mid = finite_range(inc.grains.iter().map(|g| g.centroid[c])).map(|(l, h)| 0.5 * (l + h));
    for g in &inc.grains {
        let inside = match (proj.slab, mid) {
            (Some(t), Some(m)) => (g.centroid[c] - m).abs() <= 0.5 * t,
            _ => true,
        };
        shown.insert(g.id, inside);
    }
    // Extent: the shown centroids and the boundary contact points of shown grains.
    let pts: Vec<Vec3> = inc
        .grains
        .iter()
        .filter(|g| shown[&g.id])
        .map(|g| g.centroid)
        .chain(
            inc.contacts
                .iter()
                .filter(|k| k.key.grain_b.is_none() && shown.get(&k.key.grain_a).copied().unwrap_or(false))
                .map(|k| k.point),
        )
        .collect();
    let xr = finite_range(pts.iter().map(|p| p[a])).unwrap_or((0.0, 1.0));
    let yr = finite_range(pts.iter().map(|p| p[b])).unwrap_or((0.0, 1.0));
    let ext = (xr.1 - xr.0).max(yr.1 - yr.0);
    let (lf, lu) = si_scale(ext.max(xr.0.abs().max(xr.1.abs())).max(yr.0.abs().max(yr.1.abs())), "m");
    let pad = if ext > 0.0 { 0.04 * ext } else { 1.0 };
    let (x0, x1, y0, y1) = (xr.0 - pad, xr.1 + pad, yr.0 - pad, yr.1 + pad);
    // Equal scales: the longer side gets 640 px.
    let (dx, dy) = (x1 - x0, y1 - y0);
    let s = 640.0 / dx.max(dy);
    let (w, h) = ((dx * s).max(200.0), (dy * s).max(200.0));
    // Re-centre the shorter side if the 200 px minimum widened it.
    let (xr, yr) = (
        ((x0 + x1) / 2.0 - w / s / 2.0, (x0 + x1) / 2.0 + w / s / 2.0),
        ((y0 + y1) / 2.0 - h / s / 2.0, (y0 + y1) / 2.0 + h / s / 2.0),
    );
    let frame = Frame {
        x0: 95.0,
        y0: 90.0,
        w,
        h,
        xr: (xr.0 / lf, xr.1 / lf),
        yr: (yr.0 / lf, yr.1 / lf),
        ylog: false,
    };
    if let (Some(t), Some(m)) = (proj.slab, mid) {
        let (tf, tu) = si_scale(t, "m");
        let (mf, mu) = si_scale(m.abs(), "m");
        desc = format!(
            "slab {} ≤ {} {tu} around {} = {} {mu}",
            format_args!("|{} − {}₀|", axis_name(c), axis_name(c)),
            tick_label(0.5 * t / tf, 0.001),
            axis_name(c),
            tick_label(m / mf, 0.001)
        );
    }
    Plane {
        grains,
        shown,
        frame,
        lf,
        lu,
        desc,
        width: 95.0 + w + 190.0,
        height: 90.0 + h + 95.0,
    }
}

impl Plane<'_> {
    fn at(&self, p: &Vec3, axes: (usize, usize)) -> (f64, f64) {
        self.frame.at(p[axes.0] / self.lf, p[axes.1] / self.lf)
    }
    fn visible(&self, id: i64) -> bool {
        self.shown.get(&id).copied().unwrap_or(false)
    }
    fn mark_flagged(&self, fig: &mut Figure, axes: (usize, usize)) -> usize {
        let mut n = 0;
        for g in self.grains.values() {
            if g.flagged == Some(true) && self.visible(g.id) {
                n += 1;
                fig.items.push(Item::Circle {
                    c: self.at(&g.centroid, axes),
                    r: 7.0,
                    fill: None,
                    stroke: Some((RED, 2.0)),
                    class: Some("flagged"),
                    title: Some(format!(
                        "grain {} flagged{}",
                        g.id,
                        g.misfit.map(|m| format!(", misfit {m:.3}")).unwrap_or_default()
                    )),
                });
            }
        }
        n
    }
}

/// The force network of `inc`; returns the figure and the number of contact segments drawn.
fn network_figure(results: &ResultsFile, inc: &IncrementRecord, proj: &Proj, notes: &mut Vec<String>) -> (Figure, usize) {
    let pl = plane(results, inc, proj);
    let f = pl.frame;
    let mut fig = Figure::new(pl.width as u32, pl.height as u32);
    let (a, b) = proj.axes;
    draw_axes(
        &mut fig,
        &f,
        &format!("{} ({})", axis_name(a), pl.lu),
        &format!("{} ({})", axis_name(b), pl.lu),
        "",
    );
    // Segments: (fn, from, to, label), drawn weakest first so the strong chains stay on top.
    let mut segs = Vec::new();
    let mut missing = 0usize;
    for c in &inc.contacts {
        let Some(ga) = pl.grains.get(&c.key.grain_a) else {
            missing += 1;
            continue;
        };
        let to = match c.key.grain_b {
            Some(gb) => match pl.grains.get(&gb) {
                Some(g) => {
                    if !pl.visible(gb) {
                        continue;
                    }
                    g.centroid
                }
                None => {
                    missing += 1;
                    continue;
                }
            },
            None => c.point,
        };
        if !pl.visible(ga.id) {
            continue;
        }
        segs.push((c.normal_force.unwrap_or(f64::NAN), ga.centroid, to, c.key.to_string()));
    }
    if missing > 0 {
        notes.push(format!(
            "increment {}: {missing} contacts name a grain absent from the increment and are not drawn",
            inc.id
        ));
    }
    segs.sort_by(|x, y| match (x.0.is_nan(), y.0.is_nan()) {
        (true, true) => std::cmp::Ordering::Equal,
        (true, false) => std::cmp::Ordering::Less,
        (false, true) => std::cmp::Ordering::Greater,
        _ => x.0.total_cmp(&y.0),
    });
    let fr = finite_range(segs.iter().map(|s| s.0));
    let (fmin, fmax) = fr.map(|(l, h)| (l.min(0.0), h.max(0.0))).unwrap_or((0.0, 1.0));
    let fabs = fmin.abs().max(fmax.abs());
    let (ff, fu) = si_scale(fabs, "N");
    let span = if fmax > fmin { fmax - fmin } else { 1.0 };
    // Grain centroids under the network.
    for g in inc.grains.iter().filter(|g| pl.visible(g.id)) {
        fig.items.push(Item::Circle {
            c: pl.at(&g.centroid, proj.axes),
            r: 1.5,
            fill: Some(GREY),
            stroke: None,
            class: Some("grain"),
            title: None,
        });
    }
    let n = segs.len();
    for (fnv, p, q, label) in segs {
        let (width, color, dash) = if fnv.is_finite() {
            (0.6 + 5.4 * fnv.abs() / fabs.max(f64::MIN_POSITIVE), colormap((fnv - fmin) / span), None)
        } else {
            (0.8, GREY, Some(DASHED))
        };
        let title = if fnv.is_finite() {
            format!("contact {label}: fn = {} {fu}", sig(fnv / ff))
        } else {
            format!("contact {label}: no force")
        };
        fig.items.push(Item::Line {
            a: pl.at(&p, proj.axes),
            b: pl.at(&q, proj.axes),
            width,
            color,
            dash,
            class: Some("contact"),
            title: Some(title),
        });
    }
    let nflag = pl.mark_flagged(&mut fig, proj.axes);
    // Colour bar.
    let (bx, by, bw, bh) = (f.x0 + f.w + 30.0, f.y0, 18.0, f.h.min(400.0));
    let steps = 40;
    for k in 0..steps {
        let t0 = k as f64 / steps as f64;
        fig.rect(bx, by + bh * (1.0 - t0 - 1.0 / steps as f64), bw, bh / steps as f64 + 0.5, Some(colormap(t0 + 0.5 / steps as f64)), None);
    }
    fig.rect(bx, by, bw, bh, None, Some((BLACK, 1.0)));
    let (ticks, step) = nice_ticks(fmin / ff, fmax / ff, 5);
    for t in ticks {
        let y = by + bh * (1.0 - (t * ff - fmin) / span);
        fig.line((bx + bw, y), (bx + bw + 5.0, y), 1.0, BLACK);
        fig.text((bx + bw + 8.0, y + 4.0), 12.0, Anchor::Start, tick_label(t, step));
    }
    fig.vtext((bx + bw + 75.0, by + bh / 2.0), 14.0, format!("normal force fn ({fu}), compression > 0"));
    let title = format!("Force network, increment {} ({})", inc.id, status_word(results, inc.status));
    fig.text((f.x0 + f.w / 2.0, 30.0), 17.0, Anchor::Middle, title);
    fig.text(
        (f.x0 + f.w / 2.0, 52.0),
        13.0,
        Anchor::Middle,
        format!("{}; {n} contacts, line width and colour by fn", pl.desc),
    );
    fig.text(
        (f.x0 + f.w / 2.0, f.y0 + f.h + 62.0),
        13.0,
        Anchor::Middle,
        format!("grey dots: grain centroids; red circles: {nflag} grains flagged as mis-measured"),
    );
    if fr.is_none() {
        fig.text((f.x0 + f.w / 2.0, 72.0), 13.0, Anchor::Middle, "no solved forces in this increment (contacts grey)");
    }
    debug_assert_eq!(fig.count_class("contact"), n);
    (fig, n)
}

/// Principal values and the angle (rad, from the first plane axis) of the first of the
/// symmetric 2×2 tensor `[[sa, sab], [sab, sb]]`: λ₁,₂ = (sa + sb)/2 ± √(((sa − sb)/2)² + sab²),
/// θ₁ = ½ atan2(2 sab, sa − sb); the second direction is θ₁ + π/2.
fn principal_2d(sa: f64, sb: f64, sab: f64) -> (f64, f64, f64) {
    let m = 0.5 * (sa + sb);
    let r = (0.25 * (sa - sb).powi(2) + sab * sab).sqrt();
    (m + r, m - r, 0.5 * (2.0 * sab).atan2(sa - sb))
}

fn principal_figure(results: &ResultsFile, inc: &IncrementRecord, proj: &Proj) -> Figure {
    let pl = plane(results, inc, proj);
    let f = pl.frame;
    let (a, b) = proj.axes;
    let mut fig = Figure::new(pl.width as u32, pl.height as u32);
    draw_axes(
        &mut fig,
        &f,
        &format!("{} ({})", axis_name(a), pl.lu),
        &format!("{} ({})", axis_name(b), pl.lu),
        "",
    );
    let crosses: Vec<(&GrainRecord, (f64, f64, f64))> = inc
        .grains
        .iter()
        .filter(|g| pl.visible(g.id))
        .filter_map(|g| {
            let s = g.stress_reconstructed?;
            let p = principal_2d(s[(a, a)], s[(b, b)], s[(a, b)]);
            (p.0.is_finite() && p.1.is_finite() && p.2.is_finite()).then_some((g, p))
        })
        .collect();
    let smax = crosses.iter().fold(0.0f64, |m, (_, p)| m.max(p.0.abs()).max(p.1.abs()));
    let n_shown = pl.shown.values().filter(|v| **v).count().max(1);
    // Half-length of the largest bar: 0.45 of the mean spacing of the shown grains on the page.
    let lmax = 0.45 * (f.w * f.h / n_shown as f64).sqrt();
    let (sf, su) = si_scale(smax, "Pa");
    for (g, (l1, l2, th)) in &crosses {
        let c = pl.at(&g.centroid, proj.axes);
        for (l, ang) in [(*l1, *th), (*l2, th + std::f64::consts::FRAC_PI_2)] {
            let half = if smax > 0.0 { lmax * l.abs() / smax } else { 0.0 };
            // Page y grows downwards: the plane's second axis is flipped.
            let (dx, dy) = (half * ang.cos(), -half * ang.sin());
            fig.items.push(Item::Line {
                a: (c.0 - dx, c.1 - dy),
                b: (c.0 + dx, c.1 + dy),
                width: 1.8,
                color: if l < 0.0 { BLUE } else { RED },
                dash: None,
                class: Some("principal"),
                title: Some(format!("grain {}: {} {su}", g.id, sig(l / sf))),
            });
        }
    }
    let nflag = pl.mark_flagged(&mut fig, proj.axes);
    fig.text(
        (f.x0 + f.w / 2.0, 30.0),
        17.0,
        Anchor::Middle,
        format!("Principal stresses of the grains, increment {} ({})", inc.id, status_word(results, inc.status)),
    );
    fig.text(
        (f.x0 + f.w / 2.0, 52.0),
        13.0,
        Anchor::Middle,
        format!(
            "reconstructed stress (Eq. 5), {}-{} block; {}; {} grains",
            axis_name(a),
            axis_name(b),
            pl.desc,
            crosses.len()
        ),
    );
    fig.text(
        (f.x0 + f.w / 2.0, f.y0 + f.h + 62.0),
        13.0,
        Anchor::Middle,
        format!(
            "bar length ∝ |principal stress| (longest {} {su}); blue compression, red tension; red circles: {nflag} flagged",
            sig(smax / sf)
        ),
    );
    if crosses.is_empty() {
        fig.text((f.x0 + f.w / 2.0, f.y0 + 20.0), 13.0, Anchor::Middle, "no reconstructed stresses in this increment");
    }
    fig
}

// ---------------------------------------------------------------------------------------------
// Histograms.

/// The threshold stated by a flag rule such as `grain_misfit > 3 (robust z-score)`: the first
/// number after a `>`.
fn rule_threshold(rule: &str) -> Option<f64> {
    let rest = &rule[rule.find('>')? + 1..];
    let rest = rest.trim_start_matches('=').trim_start();
    let end = rest
        .char_indices()
        .find(|(_, c)| !(c.is_ascii_digit() || matches!(c, '.' | 'e' | 'E' | '-' | '+')))
        .map(|(i, _)| i)
        .unwrap_or(rest.len());
    // Trim a trailing exponent sign or letter that belongs to the text, not the number.
    let mut s = &rest[..end];
    while !s.is_empty() {
        if let Ok(v) = s.parse::<f64>() {
            return v.is_finite().then_some(v);
        }
        s = &s[..s.len() - 1];
    }
    None
}

/// Bin edges and counts of `values` over `[lo, hi]` with `n` bins (the last bin closed).
fn histogram(values: &[f64], lo: f64, hi: f64, n: usize) -> Vec<usize> {
    let mut counts = vec![0usize; n];
    let w = (hi - lo) / n as f64;
    for &v in values {
        if v.is_finite() && v >= lo && v <= hi {
            let k = (((v - lo) / w).floor() as usize).min(n - 1);
            counts[k] += 1;
        }
    }
    counts
}

fn bin_count(n: usize) -> usize {
    ((n as f64).sqrt().ceil() as usize).clamp(5, 40)
}

#[allow(clippy::too_many_arguments)]
fn histogram_figure(
    values: &[f64],
    marks: &[(f64, Rgb, String)],
    xlabel: &str,
    ylabel: &str,
    title: &str,
    subtitle: &str,
    ylog: bool,
    empty: &str,
) -> Figure {
    let mut fig = Figure::new(760, 520);
    let vals: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    // Bins span the values; the frame also shows the marks (a threshold beyond every value).
    let (lo, hi) = match finite_range(vals.iter().copied()) {
        Some((l, h)) if h > l => (l, h),
        Some((l, h)) => (l - 0.5, h + 0.5),
        None => finite_range(marks.iter().map(|m| m.0)).map(|(l, h)| (l - 0.5, h + 0.5)).unwrap_or((0.0, 1.0)),
    };
    let (flo, fhi) = finite_range([lo, hi].into_iter().chain(marks.iter().map(|m| m.0))).unwrap_or((lo, hi));
    let nb = bin_count(vals.len());
    let counts = histogram(&vals, lo, hi, nb);
    let cmax = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let yr = if ylog { (0.5, 10f64.powf((cmax * 2.0).log10().ceil()).max(10.0)) } else { (0.0, cmax * 1.1) };
    let f = Frame {
        x0: 100.0,
        y0: 80.0,
        w: 620.0,
        h: 340.0,
        xr: padded(flo, fhi),
        yr,
        ylog,
    };
    draw_axes(&mut fig, &f, xlabel, ylabel, "");
    fig.text((f.x0 + f.w / 2.0, 30.0), 17.0, Anchor::Middle, title);
    fig.text((f.x0 + f.w / 2.0, 52.0), 13.0, Anchor::Middle, subtitle);
    let bw = (hi - lo) / nb as f64;
    for (k, &c) in counts.iter().enumerate() {
        if c == 0 {
            continue;
        }
        let (x0, x1) = (f.px(lo + k as f64 * bw), f.px(lo + (k + 1) as f64 * bw));
        let (ytop, ybot) = (f.py(c as f64), f.py(yr.0));
        fig.items.push(Item::Rect {
            x: x0,
            y: ytop,
            w: x1 - x0,
            h: ybot - ytop,
            fill: Some(Rgb(120, 160, 200)),
            stroke: Some((Rgb(40, 70, 110), 1.0)),
            class: Some("bar"),
        });
    }
    for (k, (x, color, label)) in marks.iter().enumerate() {
        let px = f.px(*x);
        fig.items.push(Item::Line {
            a: (px, f.y0),
            b: (px, f.y0 + f.h),
            width: 2.0,
            color: *color,
            dash: Some(DASHED),
            class: Some("mark"),
            title: None,
        });
        // Labels near the right edge go to the left of their line.
        let right = px > f.x0 + 0.75 * f.w;
        fig.items.push(Item::Text {
            pos: (if right { px - 5.0 } else { px + 5.0 }, f.y0 + 18.0 + 18.0 * k as f64),
            size: 13.0,
            anchor: if right { Anchor::End } else { Anchor::Start },
            vertical: false,
            color: *color,
            text: label.clone(),
        });
    }
    if vals.is_empty() {
        fig.text((f.x0 + f.w / 2.0, f.y0 + f.h / 2.0), 14.0, Anchor::Middle, empty);
    }
    fig
}

/// The χ² rule's threshold on the misfit axis, `chi2inv(1 − α, dof)/dof · max(1, (κ̂/κ)²)`, for
/// the most common `grain_dof` of the increment, with that dof. The misfit is χ²/dof at the
/// written κ (`noise_scale`), and a grain is flagged at κ_f² = max(κ², κ̂²) (κ̂ the written
/// `noise_scale_estimate`: with stated stds κ = 1 and the stated noise is a floor; otherwise
/// κ = κ̂) — docs/diagnostics.md. `None` for another rule, or without α, the dofs or the scales.
fn chi2_misfit_threshold(rule: &str, inc: &IncrementRecord) -> Option<(f64, usize)> {
    let rest = &rule[rule.find("chi2inv(1 -")? + "chi2inv(1 -".len()..];
    let alpha: f64 = rest[..rest.find(',')?].trim().parse().ok()?;
    if !(alpha > 0.0 && alpha < 1.0) {
        return None;
    }
    let mut counts: std::collections::BTreeMap<usize, usize> = std::collections::BTreeMap::new();
    for g in &inc.grains {
        if let Some(&d) = g.extra.get("grain_dof") {
            if d.is_finite() && d >= 1.0 {
                *counts.entry(d as usize).or_default() += 1;
            }
        }
    }
    // The most common dof; on a tie the larger (the full one of a well-contacted grain).
    let (&dof, _) = counts.iter().max_by_key(|&(&d, &n)| (n, d))?;
    let kappa = *inc.extra.get("noise_scale")?;
    let estimate = *inc.extra.get("noise_scale_estimate")?;
    if !(kappa > 0.0 && kappa.is_finite() && estimate.is_finite()) {
        return None;
    }
    let ratio = (estimate / kappa).powi(2).max(1.0);
    let t = crate::diagnostics::stats::chi2_quantile(dof as f64, 1.0 - alpha) / dof as f64 * ratio;
    t.is_finite().then_some((t, dof))
}

fn misfit_figure(results: &ResultsFile, inc: &IncrementRecord) -> Figure {
    let vals: Vec<f64> = inc.grains.iter().filter_map(|g| g.misfit).collect();
    let nflag = inc.grains.iter().filter(|g| g.flagged == Some(true)).count();
    let rule = &results.meta.flag_rule;
    let marks: Vec<(f64, Rgb, String)> = rule_threshold(rule)
        .map(|t| (t, RED, format!("threshold {}", sig(t))))
        .or_else(|| chi2_misfit_threshold(rule, inc).map(|(t, dof)| (t, RED, format!("threshold {} (dof {dof})", sig(t)))))
        .into_iter()
        .collect();
    let subtitle = if rule.is_empty() {
        format!("{} grains with a misfit; no flag rule in the file", vals.iter().filter(|v| v.is_finite()).count())
    } else {
        // The rule up to its noise clause: the whole of it overflows the figure (it is in the file).
        let short = rule.split(" (noise:").next().unwrap_or(rule);
        format!("{} grains with a misfit; flag rule: {short}", vals.iter().filter(|v| v.is_finite()).count())
    };
    histogram_figure(
        &vals,
        &marks,
        "grain misfit (dimensionless)",
        "grains",
        &format!("Misfit of the grains, increment {} ({nflag} flagged)", inc.id),
        &subtitle,
        false,
        "no misfit values in this increment",
    )
}

/// The compressive grain–grain normal forces of `inc` (the contacts of the network statistics'
/// `mean_normal_force`, docs/diagnostics.md: a contact without a normal takes the direction from
/// grain_a's centroid to grain_b's, as there), and the number of solved contacts in all.
fn compressive_normal_forces(inc: &IncrementRecord) -> (Vec<f64>, usize) {
    let centroid: HashMap<i64, Vec3> = inc.grains.iter().map(|g| (g.id, g.centroid)).collect();
    let normal_force = |c: &crate::output::netcdf::ContactRecordOut| -> Option<f64> {
        if let Some(f) = c.normal_force {
            return Some(f);
        }
        let (f, b) = (c.force?, c.key.grain_b?);
        let n = (centroid.get(&b)? - centroid.get(&c.key.grain_a)?).try_normalize(0.0)?;
        Some(-f.dot(&n))
    };
    let solved: Vec<(bool, f64)> =
        inc.contacts.iter().filter_map(|c| normal_force(c).filter(|v| v.is_finite()).map(|f| (c.key.grain_b.is_some(), f))).collect();
    (solved.iter().filter(|&&(gg, f)| gg && f > 0.0).map(|&(_, f)| f).collect(), solved.len())
}

fn normal_force_figure(inc: &IncrementRecord) -> Figure {
    let (fns, solved) = compressive_normal_forces(inc);
    let mean = if fns.is_empty() { f64::NAN } else { fns.iter().sum::<f64>() / fns.len() as f64 };
    let (vals, sub, marks) = if mean.is_finite() && mean > 0.0 {
        let (mf, mu) = si_scale(mean, "N");
        (
            fns.iter().map(|v| v / mean).collect::<Vec<_>>(),
            format!(
                "{} compressive grain–grain contacts (of {solved} solved; as mean_normal_force), mean normal force ⟨fn⟩ = {} {mu}",
                fns.len(),
                sig(mean / mf)
            ),
            vec![(1.0, RED, "mean".to_string())],
        )
    } else {
        (Vec::new(), "no positive mean normal force in this increment".to_string(), Vec::new())
    };
    histogram_figure(
        &vals,
        &marks,
        "normal force / mean normal force, fn / ⟨fn⟩",
        "contacts (log scale)",
        &format!("Distribution of the normal forces, increment {}", inc.id),
        &sub,
        true,
        "no solved normal forces in this increment",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn principal_2d_of_a_known_tensor() {
        // [[3, 1], [1, 3]]: eigenvalues 4 and 2, the first along (1, 1)/√2 (45°).
        let (l1, l2, th) = principal_2d(3.0, 3.0, 1.0);
        assert!((l1 - 4.0).abs() < 1e-14 && (l2 - 2.0).abs() < 1e-14);
        assert!((th - std::f64::consts::FRAC_PI_4).abs() < 1e-14);
        // Diagonal, larger along b: λ₁ = 5 at 90°.
        let (l1, l2, th) = principal_2d(-1.0, 5.0, 0.0);
        assert_eq!((l1, l2), (5.0, -1.0));
        assert!((th - std::f64::consts::FRAC_PI_2).abs() < 1e-14);
    }

    #[test]
    fn nice_ticks_are_round_and_inside() {
        let (t, s) = nice_ticks(0.0, 10.0, 5);
        assert_eq!(s, 2.0);
        assert_eq!(t, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        // Range 0.054 / 5 = 0.0108 per tick: the next round step is 0.02.
        let (t, s) = nice_ticks(-0.013, 0.041, 5);
        assert_eq!(s, 0.02);
        assert_eq!(t.len(), 3);
        assert!(t.iter().zip([0.0, 0.02, 0.04]).all(|(a, b)| (a - b).abs() < 1e-15), "{t:?}");
        assert!(t.iter().all(|v| (-0.013..=0.041).contains(v)));
    }

    #[test]
    fn si_scale_picks_the_prefix() {
        assert_eq!(si_scale(2.5e4, "Pa"), (1e3, "kPa".into()));
        assert_eq!(si_scale(1.5e-3, "N"), (1e-3, "mN".into()));
        assert_eq!(si_scale(0.02, "m"), (1e-3, "mm".into()));
        assert_eq!(si_scale(0.0, "N"), (1.0, "N".into()));
    }

    #[test]
    fn threshold_from_the_flag_rule() {
        assert_eq!(rule_threshold("grain_misfit > 3 (robust z-score)"), Some(3.0));
        assert_eq!(rule_threshold("misfit >= 2.5e1 chi-square"), Some(25.0));
        assert_eq!(rule_threshold("median/MAD > 3.5"), Some(3.5));
        assert_eq!(rule_threshold("chi-square quantile 0.999"), None);
        assert_eq!(rule_threshold(""), None);
    }

    #[test]
    fn the_normal_force_histogram_takes_the_contacts_of_mean_normal_force() {
        use crate::output::netcdf::{ContactKey, ContactRecordOut};
        let mut inc = IncrementRecord::new(1);
        let n = Vec3::new(0.0, 0.0, 1.0);
        // fn = −f·n: 2 and 4 N compressive grain–grain, −1 N tensile, 9 N on a wall.
        for (key, fz) in [
            (ContactKey::grains(1, 2), -2.0),
            (ContactKey::grains(1, 3), -4.0),
            (ContactKey::grains(2, 3), 1.0),
            (ContactKey::boundary(1, "zmin"), -9.0),
        ] {
            inc.contacts.push(ContactRecordOut::new(key, Vec3::zeros(), Some(n), Some(Vec3::new(0.0, 0.0, fz)), None));
        }
        let (fns, solved) = compressive_normal_forces(&inc);
        assert_eq!((fns, solved), (vec![2.0, 4.0], 4));
        // Without a normal: the centroid-to-centroid direction, here from grain 1 at 0 to grain 4
        // at (0, 0, 2): fn = 3 N.
        inc.grains.push(GrainRecord::new(1, Vec3::zeros(), 1e-9));
        inc.grains.push(GrainRecord::new(4, Vec3::new(0.0, 0.0, 2.0), 1e-9));
        inc.contacts.push(ContactRecordOut::new(ContactKey::grains(1, 4), Vec3::zeros(), None, Some(Vec3::new(0.0, 0.0, -3.0)), None));
        let (fns, solved) = compressive_normal_forces(&inc);
        assert_eq!((fns, solved), (vec![2.0, 4.0, 3.0], 5));
    }

    #[test]
    fn chi2_threshold_on_the_misfit_axis() {
        let rule = "chi2 > chi2inv(1 - 1e-3, dof) of the standardised stress misfit (noise: stated)";
        let mut inc = IncrementRecord::new(1);
        // Four grains of 6 dof, one of 3: the threshold is that of 6 dof.
        for (i, dof) in [6.0, 6.0, 3.0, 6.0, 6.0].into_iter().enumerate() {
            let mut g = GrainRecord::new(i as i64, Vec3::zeros(), 1e-9);
            g.extra.insert("grain_dof".into(), dof);
            inc.grains.push(g);
        }
        assert_eq!(chi2_misfit_threshold(rule, &inc), None, "no noise scales: no threshold");
        inc.extra.insert("noise_scale".into(), 1.0);
        inc.extra.insert("noise_scale_estimate".into(), 0.5);
        // chi2inv(0.999, 6) = 22.4577 (tables): the stated noise is the floor.
        let (t, dof) = chi2_misfit_threshold(rule, &inc).unwrap();
        assert_eq!(dof, 6);
        assert!((t - 22.4577 / 6.0).abs() < 1e-4, "{t}");
        // A robust estimate above the stated noise raises the flags' threshold by (κ̂/κ)².
        inc.extra.insert("noise_scale_estimate".into(), 2.0);
        assert!((chi2_misfit_threshold(rule, &inc).unwrap().0 - 4.0 * 22.4577 / 6.0).abs() < 1e-3);
        // Reported at the robust scale (κ = κ̂): no factor.
        inc.extra.insert("noise_scale".into(), 2.0);
        assert!((chi2_misfit_threshold(rule, &inc).unwrap().0 - 22.4577 / 6.0).abs() < 1e-4);
        assert_eq!(chi2_misfit_threshold("grain_misfit > 3 (robust z-score)", &inc), None);
    }

    #[test]
    fn histogram_counts_every_value_once() {
        let v = [0.0, 0.1, 0.5, 0.99, 1.0, f64::NAN];
        let c = histogram(&v, 0.0, 1.0, 2);
        assert_eq!(c, vec![2, 3]);
    }

    #[test]
    fn four_significant_digits_after_rounding() {
        assert_eq!(sig(-99.99996), "-100.0");
        assert_eq!(sig(672.5581), "672.6");
        assert_eq!(sig(0.0012345), "0.001234");
        assert_eq!(sig(0.0), "0");
    }

    #[test]
    fn axes_parse() {
        assert_eq!(parse_axes("xz"), Some((0, 2)));
        assert_eq!(parse_axes("YX"), Some((1, 0)));
        assert_eq!(parse_axes("xx"), None);
        assert_eq!(parse_axes("xw"), None);
        assert_eq!(parse_axes("xyz"), None);
    }

    #[test]
    fn dash_pieces_cover_the_segment() {
        let p = dash_pieces((0.0, 0.0), (20.0, 0.0), 6.0, 4.0);
        assert_eq!(p.len(), 2);
        assert_eq!(p[1], ((10.0, 0.0), (16.0, 0.0)));
    }

    /// Two grains 1 mm apart on x with a contact of fn = 1 N and a boundary contact of fn = 2 N:
    /// widths 0.6 + 5.4·|fn|/max|fn| = 3.3 and 6.0 px, colours viridis(fn / 2) (the scale runs
    /// from min(0, fn) to max fn), and the boundary segment ends at the contact point.
    #[test]
    fn network_segments_scale_with_the_normal_force() {
        use crate::output::netcdf::{ContactKey, ContactRecordOut, ResultsMeta};
        let mut inc = IncrementRecord::new(1);
        inc.grains = vec![
            GrainRecord::new(1, Vec3::new(0.0, 0.0, 0.0), 1e-9),
            GrainRecord::new(2, Vec3::new(1e-3, 0.0, 0.0), 1e-9),
        ];
        let n = Vec3::new(1.0, 0.0, 0.0);
        // fn = −f·n: a force −fn n on grain_a.
        inc.contacts = vec![
            ContactRecordOut::new(ContactKey::grains(1, 2), Vec3::new(0.5e-3, 0.0, 0.0), Some(n), Some(-n), None),
            ContactRecordOut::new(ContactKey::boundary(2, "xmax"), Vec3::new(1.5e-3, 0.0, 0.0), Some(n), Some(-2.0 * n), None),
        ];
        let r = ResultsFile::from_increments(ResultsMeta::new("t", "c", "h"), 2, vec![inc]).unwrap();
        let inc = &r.increments[0];
        let proj = Proj { axes: (0, 1), slab: None };
        let (fig, drawn) = network_figure(&r, inc, &proj, &mut Vec::new());
        assert_eq!(drawn, 2);
        let lines: Vec<_> = fig
            .items
            .iter()
            .filter_map(|i| match i {
                Item::Line { a, b, width, color, class: Some("contact"), .. } => Some((*a, *b, *width, *color)),
                _ => None,
            })
            .collect();
        assert_eq!(lines.len(), 2);
        // Weakest first.
        assert!((lines[0].2 - 3.3).abs() < 1e-12 && (lines[1].2 - 6.0).abs() < 1e-12, "{lines:?}");
        assert_eq!(lines[0].3, colormap(0.5));
        assert_eq!(lines[1].3, colormap(1.0));
        let pl = plane(&r, inc, &proj);
        assert_eq!(lines[1].0, pl.at(&Vec3::new(1e-3, 0.0, 0.0), (0, 1)));
        assert_eq!(lines[1].1, pl.at(&Vec3::new(1.5e-3, 0.0, 0.0), (0, 1)));
        // Equal scales: 1 mm on x is as many pixels as 1 mm on y would be.
        let f = pl.frame;
        assert!(((f.px(1.0) - f.px(0.0)) - (f.py(0.0) - f.py(1.0))).abs() < 1e-9);
    }

    #[test]
    fn colormap_ends_are_viridis() {
        assert_eq!(colormap(0.0), Rgb(68, 1, 84));
        assert_eq!(colormap(1.0), Rgb(253, 231, 37));
        assert_eq!(colormap(0.5), Rgb(33, 145, 140));
        assert_eq!(colormap(f64::NAN), Rgb(68, 1, 84));
    }

    #[test]
    fn svg_escapes_text() {
        let mut f = Figure::new(10, 10);
        f.text((1.0, 1.0), 10.0, Anchor::Start, "a < b & c");
        assert!(f.to_svg().contains("a &lt; b &amp; c"));
    }
}
