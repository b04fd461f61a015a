//! The progress of a run as a person sees it: on a terminal an `indicatif` bar redrawn in
//! place, otherwise (a log file, a pipe) a plain line every 10 s; and the estimate of the time
//! left: the episode rate over a recent, exponentially weighted window (the random warm-up's
//! fast episodes are forgotten within minutes, where a mean since the start kept them for the
//! whole run), in human units.

use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Where the progress goes: a bar on a terminal, or plain lines.
#[derive(Debug)]
pub enum ProgressOutput {
    /// An `indicatif` bar on stderr, redrawn in place.
    Bar(ProgressBar),
    /// A line on stderr each period.
    Lines,
}

impl ProgressOutput {
    /// A bar of `total` episodes, `done` of them finished, when stderr is a terminal; lines
    /// otherwise.
    pub fn new(total: u64, done: u64, terminal: bool) -> Self {
        if !terminal {
            return Self::Lines;
        }
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        let style = ProgressStyle::with_template("{bar:20} {pos}/{len} episodes | {wide_msg}")
            .map(|s| s.progress_chars("#>."));
        if let Ok(style) = style {
            bar.set_style(style);
        }
        bar.set_position(done);
        Self::Bar(bar)
    }

    /// How often the caller should call [`ProgressOutput::show`].
    pub fn period(&self) -> Duration {
        match self {
            Self::Bar(_) => Duration::from_millis(500),
            Self::Lines => Duration::from_secs(10),
        }
    }

    /// Shows `done` of `total` episodes and the rest of the line.
    pub fn show(&self, done: u64, total: u64, rest: &str) {
        match self {
            Self::Bar(bar) => {
                bar.set_position(done);
                bar.set_message(rest.to_string());
            }
            Self::Lines => eprintln!(
                "{} {done}/{total} episodes | {rest}",
                text_bar(done, total, 20)
            ),
        }
    }

    /// A message on its own line (above the bar on a terminal).
    pub fn note(&self, message: &str) {
        match self {
            Self::Bar(bar) => bar.println(message),
            Self::Lines => eprintln!("{message}"),
        }
    }

    /// Leaves the bar on the screen at `done` episodes.
    pub fn finish(&self, done: u64) {
        if let Self::Bar(bar) = self {
            bar.set_position(done);
            bar.abandon();
        }
    }
}

/// `[#####...............]`: `done` of `total` in `width` characters, for plain lines.
pub fn text_bar(done: u64, total: u64, width: usize) -> String {
    let filled = ((done as f64 / total.max(1) as f64).min(1.0) * width as f64) as usize;
    format!("[{}{}]", "#".repeat(filled), ".".repeat(width - filled))
}

/// The episode rate, weighted towards the last `window`: an exponentially weighted mean of
/// the rates between observations, each weighted by its share of the time, and divided by
/// the weight observed so far (as Adam corrects its moments) so that the first minutes are the
/// plain mean of what was seen, not pulled towards the first sample. Episodes end in bursts
/// (every environment of an actor at once), so that first sample is often no episode at all:
/// uncorrected, it held a resumed run's ETA at 3-5 times the truth for minutes.
#[derive(Debug, Clone)]
pub struct Eta {
    window_secs: f64,
    /// The weighted sum of the rates seen (its weights sum to `weight`).
    sum: f64,
    /// 1 - e^(-observed time / window).
    weight: f64,
    last: Option<(f64, u64)>,
}

impl Eta {
    /// A rate that forgets with time constant `window`.
    pub fn new(window: Duration) -> Self {
        Self {
            window_secs: window.as_secs_f64().max(1e-3),
            sum: 0.0,
            weight: 0.0,
            last: None,
        }
    }

    /// Records that `done` episodes were finished at `secs` since the start.
    pub fn observe(&mut self, secs: f64, done: u64) {
        if let Some((t0, d0)) = self.last {
            let dt = secs - t0;
            if dt <= 0.0 {
                return;
            }
            let now = done.saturating_sub(d0) as f64 / dt;
            let a = 1.0 - (-dt / self.window_secs).exp();
            self.sum += a * (now - self.sum);
            self.weight += a * (1.0 - self.weight);
        }
        self.last = Some((secs, done));
    }

    /// Episodes per second of the recent window (None before two observations).
    pub fn rate(&self) -> Option<f64> {
        (self.weight > 0.0).then(|| self.sum / self.weight)
    }

    /// The time `left` episodes take at the recent rate (None without a rate).
    pub fn remaining(&self, left: u64) -> Option<Duration> {
        let r = self.rate().filter(|r| *r > 0.0)?;
        Some(Duration::from_secs_f64((left as f64 / r).min(1e9)))
    }
}

/// `45 s`, `12 min`, `2 h 14 min`, `9 d 6 h`.
pub fn human(d: Duration) -> String {
    let s = d.as_secs();
    match s {
        0..60 => format!("{s} s"),
        60..3_600 => format!("{} min", s / 60),
        3_600..86_400 => format!("{} h {} min", s / 3_600, s % 3_600 / 60),
        _ => format!("{} d {} h", s / 86_400, s % 86_400 / 3_600),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_estimate_follows_the_recent_rate_not_the_warm_up() {
        let mut eta = Eta::new(Duration::from_secs(300));
        // A warm-up of 100 episodes in 10 s, then one episode every 10 s for an hour.
        eta.observe(0.0, 0);
        eta.observe(10.0, 100);
        let mut done = 100;
        for i in 1..=360 {
            done += 1;
            eta.observe(10.0 + 10.0 * f64::from(i), done);
        }
        let rate = eta.rate().expect("a rate");
        assert!((rate - 0.1).abs() < 0.01, "{rate}");
        // The mean since the start (461 episodes in 3,610 s) would say 0.128/s.
        let left = eta.remaining(1_000).expect("a time").as_secs_f64();
        assert!((9_000.0..11_000.0).contains(&left), "{left}");
    }

    /// The stated window: after a tenfold drop of the rate, the estimate is within 10% of the
    /// new rate after 4.5 time constants (22.5 min with the launcher's 5 min): the old rate's
    /// weight has fallen to e^-4.5 = 1.1%, which times a ninefold excess is 10%.
    #[test]
    fn after_a_tenfold_drop_the_estimate_follows_within_four_and_a_half_windows() {
        let window = 300.0;
        let mut eta = Eta::new(Duration::from_secs(300));
        // A warm-up at 1 episode/s for 10 minutes, observed every 10 s.
        let mut done = 0u64;
        let mut t = 0.0;
        eta.observe(t, done);
        while t < 600.0 {
            t += 10.0;
            done += 10;
            eta.observe(t, done);
        }
        assert!((eta.rate().expect("a rate") - 1.0).abs() < 1e-9);
        // Then 0.1 episode/s.
        let drop_at = t;
        let mut followed_at = None;
        while t < drop_at + 3_600.0 {
            t += 10.0;
            done += 1;
            eta.observe(t, done);
            let rate = eta.rate().expect("a rate");
            if followed_at.is_none() && (rate - 0.1).abs() <= 0.01 {
                followed_at = Some(t - drop_at);
            }
        }
        let followed = followed_at.expect("the estimate follows the drop");
        assert!(
            followed <= 4.5 * window + 10.0,
            "within 10% of the new rate only after {followed} s"
        );
        // Not at once either (it is a window, not the last sample); a mean since the start would
        // still say 0.23/s an hour after the drop.
        assert!(followed >= 3.0 * window, "{followed}");
    }

    /// A resumed run: the first look sees no episode, then every actor's environments end
    /// together, 8 episodes every 40 s (0.2/s), looked at every second.
    #[test]
    fn bursts_after_a_quiet_start_give_the_mean_rate_within_minutes() {
        let mut eta = Eta::new(Duration::from_secs(300));
        let mut done = 1_628u64;
        eta.observe(0.0, done);
        for t in 1..=120u32 {
            if t % 40 == 0 {
                done += 8;
            }
            eta.observe(f64::from(t), done);
        }
        let rate = eta.rate().expect("a rate");
        // Without the correction the estimate was 0.07/s, an ETA three times too long.
        assert!((rate - 0.2).abs() < 0.02, "{rate}");
        let left = eta.remaining(100).expect("a time").as_secs_f64();
        assert!((450.0..560.0).contains(&left), "{left}");
    }

    #[test]
    fn no_estimate_before_a_rate_is_measured() {
        let mut eta = Eta::new(Duration::from_secs(60));
        assert!(eta.remaining(10).is_none());
        eta.observe(5.0, 0);
        assert!(eta.remaining(10).is_none());
        eta.observe(15.0, 0);
        assert!(eta.remaining(10).is_none(), "a zero rate gives no time");
    }

    #[test]
    fn the_plain_bar_fills_in_proportion_and_never_overflows() {
        assert_eq!(text_bar(0, 10, 10), "[..........]");
        assert_eq!(text_bar(3, 10, 10), "[###.......]");
        assert_eq!(text_bar(25, 10, 10), "[##########]");
        assert_eq!(text_bar(5, 0, 4), "[####]");
    }

    #[test]
    fn durations_read_in_the_largest_units() {
        assert_eq!(human(Duration::from_secs(45)), "45 s");
        assert_eq!(human(Duration::from_secs(12 * 60 + 5)), "12 min");
        assert_eq!(
            human(Duration::from_secs(2 * 3_600 + 14 * 60)),
            "2 h 14 min"
        );
        assert_eq!(
            human(Duration::from_secs(9 * 86_400 + 6 * 3_600 + 59)),
            "9 d 6 h"
        );
    }
}
