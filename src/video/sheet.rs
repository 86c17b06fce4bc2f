//! Contact sheets: the observation and every k-th imagined frame in a row, labelled, with the
//! instruction and the predicted actions printed underneath (8x8 public-domain glyphs).

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

/// Glyph cell size in pixels at scale 1.
pub const GLYPH_PX: u32 = 8;
const GAP: u32 = 4;
const MARGIN: u32 = 6;
const BACKGROUND: Rgb<u8> = Rgb([24, 24, 24]);
const TEXT: Rgb<u8> = Rgb([235, 235, 235]);
const LABEL: Rgb<u8> = Rgb([255, 210, 80]);

/// Draws `text` with its top-left corner at (x, y); characters without a glyph print as '?'.
/// Returns the x after the last character.
pub fn draw_text(
    img: &mut RgbImage,
    x: u32,
    y: u32,
    text: &str,
    scale: u32,
    color: Rgb<u8>,
) -> u32 {
    let mut cx = x;
    for ch in text.chars() {
        let glyph = font8x8::BASIC_FONTS
            .get(ch)
            .or_else(|| font8x8::BASIC_FONTS.get('?'))
            .unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8u32 {
                if bits & (1 << col) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let px = cx + col * scale + dx;
                        let py = y + row as u32 * scale + dy;
                        if px < img.width() && py < img.height() {
                            img.put_pixel(px, py, color);
                        }
                    }
                }
            }
        }
        cx += GLYPH_PX * scale;
    }
    cx
}

/// Greedy word wrap to at most `cols` characters per line.
fn wrap(text: &str, cols: usize) -> Vec<String> {
    // Lines that fit keep their spacing (aligned action tables).
    if text.chars().count() <= cols {
        return vec![text.to_string()];
    }
    let mut lines = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        let mut word = word.to_string();
        while word.chars().count() > cols {
            let head: String = word.chars().take(cols).collect();
            word = word.chars().skip(cols).collect();
            if !cur.is_empty() {
                lines.push(std::mem::take(&mut cur));
            }
            lines.push(head);
        }
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > cols {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(&word);
    }
    if !cur.is_empty() || lines.is_empty() {
        lines.push(cur);
    }
    lines
}

/// What goes on a contact sheet.
pub struct ContactSheet<'a> {
    pub observation: &'a RgbImage,
    pub frames: &'a [RgbImage],
    /// Take every k-th imagined frame (k >= 1).
    pub every: usize,
    /// Caption lines (instruction, action table, ...), wrapped to the sheet width.
    pub caption: &'a [String],
}

/// Renders a contact sheet.
pub fn contact_sheet(s: &ContactSheet<'_>) -> RgbImage {
    let every = s.every.max(1);
    let picked: Vec<(usize, &RgbImage)> = s.frames.iter().enumerate().step_by(every).collect();
    let tiles: Vec<(String, &RgbImage)> = std::iter::once(("obs".to_string(), s.observation))
        .chain(picked.into_iter().map(|(i, f)| (format!("t{i}"), f)))
        .collect();
    let tile_h = tiles.iter().map(|(_, t)| t.height()).max().unwrap_or(0);
    let width = tiles.iter().map(|(_, t)| t.width()).sum::<u32>()
        + GAP * (tiles.len() as u32 - 1)
        + 2 * MARGIN;
    let scale = if tile_h >= 192 { 2 } else { 1 };
    let line_h = GLYPH_PX * scale + 4;
    let cols = ((width - 2 * MARGIN) / (GLYPH_PX * scale)).max(8) as usize;
    let lines: Vec<String> = s.caption.iter().flat_map(|c| wrap(c, cols)).collect();
    let label_h = line_h;
    let height = MARGIN + label_h + tile_h + MARGIN + lines.len() as u32 * line_h + MARGIN;
    let mut img = RgbImage::from_pixel(width, height, BACKGROUND);
    let mut x = MARGIN;
    for (label, t) in &tiles {
        draw_text(&mut img, x, MARGIN, label, scale, LABEL);
        image::imageops::replace(&mut img, *t, x as i64, (MARGIN + label_h) as i64);
        x += t.width() + GAP;
    }
    let mut y = MARGIN + label_h + tile_h + MARGIN;
    for l in &lines {
        draw_text(&mut img, MARGIN, y, l, scale, TEXT);
        y += line_h;
    }
    img
}

/// Puts `a` (left) and `b` (right) next to each other, top-aligned, with a small gap.
pub fn side_by_side(a: &RgbImage, b: &RgbImage) -> RgbImage {
    let w = a.width() + GAP + b.width();
    let h = a.height().max(b.height());
    let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
    image::imageops::replace(&mut img, a, 0, 0);
    image::imageops::replace(&mut img, b, (a.width() + GAP) as i64, 0);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_words_and_long_tokens() {
        assert_eq!(
            wrap("pick up the coke can", 10),
            vec!["pick up", "the coke", "can"]
        );
        assert_eq!(wrap("abcdefghijkl", 5), vec!["abcde", "fghij", "kl"]);
        assert_eq!(wrap("", 5), vec![""]);
    }

    #[test]
    fn sheet_has_tiles_and_text() {
        let obs = RgbImage::from_pixel(32, 32, Rgb([255, 0, 0]));
        let frames: Vec<RgbImage> = (0..5)
            .map(|_| RgbImage::from_pixel(32, 32, Rgb([0, 0, 255])))
            .collect();
        let caption = vec!["pick up the coke can".to_string()];
        let img = contact_sheet(&ContactSheet {
            observation: &obs,
            frames: &frames,
            every: 2,
            caption: &caption,
        });
        // obs + frames 0, 2, 4 => 4 tiles.
        assert_eq!(img.width(), 4 * 32 + 3 * GAP + 2 * MARGIN);
        let tile_y = MARGIN + GLYPH_PX + 4 + 1;
        assert_eq!(img.get_pixel(MARGIN + 1, tile_y).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(MARGIN + 32 + GAP + 1, tile_y).0, [0, 0, 255]);
        // The caption area has lit text pixels.
        let text_top = MARGIN + GLYPH_PX + 4 + 32 + MARGIN;
        let lit = (text_top..img.height())
            .flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|(x, y)| img.get_pixel(*x, *y).0 == TEXT.0)
            .count();
        assert!(lit > 50, "caption not drawn ({lit} pixels)");
    }

    #[test]
    fn side_by_side_places_both() {
        let a = RgbImage::from_pixel(4, 6, Rgb([1, 2, 3]));
        let b = RgbImage::from_pixel(5, 3, Rgb([9, 9, 9]));
        let s = side_by_side(&a, &b);
        assert_eq!(s.dimensions(), (4 + GAP + 5, 6));
        assert_eq!(s.get_pixel(0, 5).0, [1, 2, 3]);
        assert_eq!(s.get_pixel(4 + GAP, 0).0, [9, 9, 9]);
    }
}
