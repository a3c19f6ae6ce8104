//! The report's colours: the Okabe–Ito palette, distinguishable under the common forms of
//! colour blindness (Okabe & Ito, "Color Universal Design", 2008), plus light tints of it for
//! backgrounds. Sequential values (the pattern overlap) use viridis, which is
//! colour-blind-safe and stays ordered in greyscale.

use plotters::style::RGBColor;

pub const ORANGE: RGBColor = RGBColor(0xE6, 0x9F, 0x00);
pub const SKY_BLUE: RGBColor = RGBColor(0x56, 0xB4, 0xE9);
pub const BLUISH_GREEN: RGBColor = RGBColor(0x00, 0x9E, 0x73);
pub const YELLOW: RGBColor = RGBColor(0xF0, 0xE4, 0x42);
pub const BLUE: RGBColor = RGBColor(0x00, 0x72, 0xB2);
pub const VERMILLION: RGBColor = RGBColor(0xD5, 0x5E, 0x00);
pub const REDDISH_PURPLE: RGBColor = RGBColor(0xCC, 0x79, 0xA7);
pub const BLACK: RGBColor = RGBColor(0x00, 0x00, 0x00);
pub const GREY: RGBColor = RGBColor(0x80, 0x80, 0x80);
pub const LIGHT_GREY: RGBColor = RGBColor(0xE8, 0xE8, 0xE8);
pub const WHITE: RGBColor = RGBColor(0xFF, 0xFF, 0xFF);

/// The trigger markers' colour (the similarity chart's circles), used for nothing else:
/// tests count the markers, and find them in a screenshot, by it.
pub const TRIGGER: RGBColor = VERMILLION;
/// A kept group in the pattern maps, likewise used for nothing else.
pub const KEPT: RGBColor = BLUE;

/// `c` mixed with white: `amount` 0 is white, 1 is `c`. Opaque, so it prints and
/// screenshots the same everywhere.
pub fn tint(c: RGBColor, amount: f64) -> RGBColor {
    let mix = |v: u8| (255.0 - (255.0 - v as f64) * amount).round() as u8;
    RGBColor(mix(c.0), mix(c.1), mix(c.2))
}

/// `#RRGGBB`, as the SVG backend writes colours.
pub fn hex(c: RGBColor) -> String {
    format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tint_goes_from_white_to_the_colour() {
        assert_eq!(tint(BLUE, 0.0), WHITE);
        assert_eq!(tint(BLUE, 1.0), BLUE);
        assert_eq!(hex(VERMILLION), "#D55E00");
    }
}
