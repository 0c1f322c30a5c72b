use std::time::Duration;

use crate::WebhookError;

/// The longest `Retry-After` a receiver may ask for.
pub const MAX_RETRY_AFTER: Duration = Duration::from_secs(24 * 3600);

/// Delays between delivery attempts; the first attempt goes out at once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Backoff {
    pub delays: Vec<Duration>,
}

impl Default for Backoff {
    /// The Standard Webhooks schedule: 5 s, 5 min, 30 min, 2 h, 5 h, 10 h, 10 h.
    fn default() -> Self {
        const MIN: u64 = 60;
        const HOUR: u64 = 60 * MIN;
        let secs = [
            5,
            5 * MIN,
            30 * MIN,
            2 * HOUR,
            5 * HOUR,
            10 * HOUR,
            10 * HOUR,
        ];
        Self {
            delays: secs.into_iter().map(Duration::from_secs).collect(),
        }
    }
}

impl Backoff {
    /// Parses a comma-separated list such as `5s,5m,30m,2h`; units are `ms`, `s`, `m`,
    /// `h` and `d`.
    pub fn parse(spec: &str) -> Result<Self, WebhookError> {
        let delays = spec
            .split(',')
            .map(|part| parse_duration(part.trim()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { delays })
    }

    /// How long to wait before the next attempt once `attempts_made` attempts have failed,
    /// or `None` when the schedule is exhausted. Zero attempts made means go now.
    pub fn delay_after(&self, attempts_made: u32) -> Option<Duration> {
        match attempts_made.checked_sub(1) {
            None => Some(Duration::ZERO),
            Some(i) => self.delays.get(usize::try_from(i).ok()?).copied(),
        }
    }

    /// When to try again after `attempts_made` failed attempts: the schedule's delay with
    /// ±10 % of jitter (so that a receiver that comes back is not hit by every retry at
    /// once), and no sooner than the receiver asked with `Retry-After` (capped at a day).
    /// None when the schedule is exhausted.
    pub fn next_delay(
        &self,
        attempts_made: u32,
        retry_after: Option<Duration>,
    ) -> Option<Duration> {
        let planned = self.delay_after(attempts_made)?;
        let jittered = planned.mul_f64(rand::random_range(0.9..=1.1));
        let asked = retry_after.map_or(Duration::ZERO, |d| d.min(MAX_RETRY_AFTER));
        Some(jittered.max(asked))
    }

    /// Attempts in all: the first plus one after each delay.
    pub fn max_attempts(&self) -> usize {
        self.delays.len() + 1
    }
}

fn parse_duration(part: &str) -> Result<Duration, WebhookError> {
    let invalid = || {
        WebhookError::InvalidBackoff(format!("{part:?} is not a duration like 30s, 5m, 2h or 1d"))
    };
    let split = part
        .find(|c: char| !c.is_ascii_digit())
        .ok_or_else(invalid)?;
    let (number, unit) = part.split_at(split);
    let n: u64 = number.parse().map_err(|_| invalid())?;
    let scale = match unit {
        "ms" => return Ok(Duration::from_millis(n)),
        "s" => 1,
        "m" => 60,
        "h" => 3600,
        "d" => 86_400,
        _ => return Err(invalid()),
    };
    n.checked_mul(scale)
        .map(Duration::from_secs)
        .ok_or_else(invalid)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secs(s: u64) -> Duration {
        Duration::from_secs(s)
    }

    #[test]
    fn default_is_standard_webhooks_schedule() {
        let b = Backoff::default();
        assert_eq!(
            b.delays,
            [
                secs(5),
                secs(300),
                secs(1800),
                secs(7200),
                secs(18_000),
                secs(36_000),
                secs(36_000)
            ]
        );
        assert_eq!(b.max_attempts(), 8);
    }

    #[test]
    fn parse_accepts_units() {
        let b = Backoff::parse("5s, 5m,30m ,2h,1d,250ms").unwrap();
        assert_eq!(
            b.delays,
            [
                secs(5),
                secs(300),
                secs(1800),
                secs(7200),
                secs(86_400),
                Duration::from_millis(250)
            ]
        );
    }

    #[test]
    fn parse_rejects_garbage() {
        for spec in [
            "",
            "5",
            "s",
            "5x",
            "5s,",
            "-5s",
            "1.5h",
            "5 s",
            "99999999999999999999s",
            "18446744073709551615d",
        ] {
            assert!(
                matches!(Backoff::parse(spec), Err(WebhookError::InvalidBackoff(_))),
                "{spec}"
            );
        }
    }

    #[test]
    fn the_next_delay_is_jittered_and_waits_for_the_receiver() {
        let backoff = Backoff::parse("100s,200s").unwrap();
        let delays: Vec<Duration> = (0..200)
            .map(|_| backoff.next_delay(1, None).unwrap())
            .collect();
        assert!(
            delays.iter().all(|d| (secs(90)..=secs(110)).contains(d)),
            "{delays:?}"
        );
        assert!(delays.iter().any(|d| *d != delays[0]), "no jitter");
        assert_eq!(backoff.next_delay(2, Some(secs(600))), Some(secs(600)));
        assert!(backoff.next_delay(2, Some(secs(1))).unwrap() >= secs(180));
        assert_eq!(
            backoff.next_delay(1, Some(secs(30 * 24 * 3600))),
            Some(MAX_RETRY_AFTER)
        );
        assert_eq!(backoff.next_delay(3, Some(secs(5))), None);
    }

    #[test]
    fn delay_after_walks_the_schedule() {
        let b = Backoff::parse("5s,5m,30m,2h").unwrap();
        assert_eq!(b.delay_after(0), Some(Duration::ZERO));
        assert_eq!(b.delay_after(1), Some(secs(5)));
        assert_eq!(b.delay_after(2), Some(secs(300)));
        assert_eq!(b.delay_after(4), Some(secs(7200)));
        assert_eq!(b.delay_after(5), None);
        assert_eq!(b.delay_after(u32::MAX), None);
    }
}
