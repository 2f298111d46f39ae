//! The colours of every picture: the scenario renders, their GIF palette and the charts.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Rgb(pub u8, pub u8, pub u8);

pub(crate) const WHITE: Rgb = Rgb(255, 255, 255);
pub(crate) const INK: Rgb = Rgb(20, 20, 20);
pub(crate) const GRID: Rgb = Rgb(232, 232, 232);
pub(crate) const PANEL: Rgb = Rgb(244, 244, 244);
pub(crate) const AV: Rgb = Rgb(0, 0, 0);
pub(crate) const PED: Rgb = Rgb(215, 25, 28);
pub(crate) const PED_FAR: Rgb = Rgb(150, 150, 150);
pub(crate) const PERSONAL: Rgb = Rgb(230, 170, 0);
pub(crate) const GOAL: Rgb = Rgb(0, 140, 60);
pub(crate) const CAR: Rgb = Rgb(90, 90, 110);
pub(crate) const PRED: Rgb = Rgb(255, 120, 0);
pub(crate) const SIGMA: Rgb = Rgb(30, 90, 220);
pub(crate) const PLAN: Rgb = Rgb(120, 40, 200);
pub(crate) const ALERT: Rgb = Rgb(230, 0, 0);
pub(crate) const WARN: Rgb = Rgb(255, 150, 0);
pub(crate) const ALERT_TEXT: Rgb = Rgb(170, 0, 0);

/// The named colours, for the GIF palette.
pub(crate) const NAMED: [Rgb; 16] = [WHITE, INK, GRID, PANEL, AV, PED, PED_FAR, PERSONAL, GOAL, CAR, PRED, SIGMA, PLAN, ALERT, WARN, ALERT_TEXT];
