//! The one typeface of every picture: a subset of DejaVu Sans compiled into the binary (see
//! `assets/fonts/LICENSE-DejaVu.txt`), so figures look the same on every machine and need no
//! system fonts. The scenario renders draw it into their tiny-skia pixmaps, the charts through
//! their plotters backend ([`rasterize`]).

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use tiny_skia::{Pixmap, PremultipliedColorU8};

use crate::palette::Rgb;

const BYTES: &[u8] = include_bytes!("../assets/fonts/DejaVuSans-subset.ttf");

fn face() -> &'static FontRef<'static> {
    static FACE: OnceLock<FontRef<'static>> = OnceLock::new();
    FACE.get_or_init(|| FontRef::try_from_slice(BYTES).expect("the embedded font parses"))
}

/// The kerned glyphs of `s` at `px` pixels per em, each with its pen position, and the line's
/// width: the one layout that measuring and drawing share.
fn layout(s: &str, px: f32) -> (Vec<(ab_glyph::GlyphId, f32)>, f32) {
    let f = face().as_scaled(PxScale::from(px));
    let mut caret = 0.0;
    let mut last = None;
    let glyphs = s
        .chars()
        .map(|ch| {
            let id = f.glyph_id(ch);
            if let Some(prev) = last {
                caret += f.kern(prev, id);
            }
            let at = caret;
            caret += f.h_advance(id);
            last = Some(id);
            (id, at)
        })
        .collect();
    (glyphs, caret)
}

/// Width in pixels of `s` set at `px` pixels per em.
pub(crate) fn text_width(s: &str, px: f32) -> f32 {
    layout(s, px).1
}

/// Height in pixels of a line at `px` pixels per em: ascent to descent.
pub(crate) fn line_height(px: f32) -> f32 {
    let f = face().as_scaled(PxScale::from(px));
    f.ascent() - f.descent()
}

/// Rasterizes `s` at `px` pixels per em: `put(x, y, coverage)` for every touched pixel, with (0,
/// 0) the top-left corner of the line box (`text_width` × `line_height`). Kerned; characters
/// outside the subset come out as the font's empty box.
pub(crate) fn rasterize(s: &str, px: f32, mut put: impl FnMut(i32, i32, f32)) {
    let font = face();
    let ascent = font.as_scaled(PxScale::from(px)).ascent();
    for (id, caret) in layout(s, px).0 {
        let Some(outline) = font.outline_glyph(id.with_scale_and_position(px, point(caret, ascent))) else { continue };
        let b = outline.px_bounds();
        outline.draw(|gx, gy, coverage| put(b.min.x as i32 + gx as i32, b.min.y as i32 + gy as i32, coverage.clamp(0.0, 1.0)));
    }
}

/// Draws `s` at `px` pixels per em with its top-left corner at (x, y), anti-aliased over what
/// the pixmap holds.
pub(crate) fn draw_text(pm: &mut Pixmap, x: f32, y: f32, s: &str, px: f32, c: Rgb) {
    let (w, h) = (pm.width() as i32, pm.height() as i32);
    let (x0, y0) = (x.round() as i32, y.round() as i32);
    let pixels = pm.pixels_mut();
    rasterize(s, px, |gx, gy, coverage| {
        let (px, py) = (x0 + gx, y0 + gy);
        if px >= 0 && py >= 0 && px < w && py < h {
            let dst = &mut pixels[(py * w + px) as usize];
            *dst = over(*dst, c, coverage);
        }
    });
}

/// `c` at opacity `a` over the premultiplied pixel `d`.
fn over(d: PremultipliedColorU8, c: Rgb, a: f32) -> PremultipliedColorU8 {
    let mix = |src: u8, dst: u8| (src as f32 * a + dst as f32 * (1.0 - a)).round().clamp(0.0, 255.0) as u8;
    let alpha = mix(255, d.alpha());
    let ch = |src: u8, dst: u8| mix(src, dst).min(alpha);
    PremultipliedColorU8::from_rgba(ch(c.0, d.red()), ch(c.1, d.green()), ch(c.2, d.blue()), alpha).expect("channels ≤ alpha")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_drawn_in_its_colour_and_measured_by_its_glyphs() {
        let mut pm = Pixmap::new(120, 30).unwrap();
        pm.fill(tiny_skia::Color::WHITE);
        draw_text(&mut pm, 2.0, 2.0, "HBS 42", 16.0, Rgb(200, 0, 0));
        let inked: Vec<_> = pm.pixels().iter().filter(|p| p.green() < 128).collect();
        assert!(inked.len() > 40, "{} dark pixels", inked.len());
        // Fully covered pixels are the text colour itself, not a blend.
        assert!(pm.pixels().iter().any(|p| (p.red(), p.green(), p.blue()) == (200, 0, 0)));
        // Proportional: "W" is wider than "i", and width grows with size.
        assert!(text_width("W", 16.0) > 2.0 * text_width("i", 16.0));
        assert!((text_width("HBS", 32.0) - 2.0 * text_width("HBS", 16.0)).abs() < 0.5);
        // Nothing is drawn outside the pixmap, even for text that runs off it.
        draw_text(&mut pm, 100.0, 20.0, "overflowing text", 16.0, Rgb(0, 0, 0));
    }
}
