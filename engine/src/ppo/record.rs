//! What a run keeps of its past, bounded whatever its length: the [`EpisodeRecord`] (the count,
//! the last [`RECENT_EPISODES`] episodes, a learning [`Curve`]) and the weight-vector curve.
//! Both are in every [`Checkpoint`](super::Checkpoint), so its size does not grow with the run;
//! a caller that wants every episode takes them from [`Hooks::episodes`](super::Hooks::episodes).
use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{Episode, packed};

/// Most points a [`Curve`] holds (even: a full curve merges into half as many).
pub const MAX_CURVE_POINTS: usize = 1000;

/// Episodes whose mean is the recent return ([`EpisodeRecord::recent_return`]).
pub const RECENT_EPISODES: usize = 100;

/// A series downsampled to at most [`MAX_CURVE_POINTS`] points: each point is the mean of
/// `span` consecutive samples (the last point of at most `span`), and when a sample would make
/// one point too many, neighbours merge pairwise and `span` doubles. What it holds depends only on
/// the samples pushed, so a run resumed from a checkpoint holds the same curve as the
/// uninterrupted run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CurveForm", into = "CurveForm")]
pub struct Curve {
    /// Numbers per sample.
    width: usize,
    /// Samples per point (a power of two).
    span: u64,
    points: Vec<CurvePoint>,
}

/// One point of a [`Curve`].
#[derive(Clone, Debug, PartialEq)]
pub struct CurvePoint {
    /// The x of its last sample (episodes finished by then).
    pub end: u64,
    /// Samples merged into it.
    pub count: u64,
    /// Each number's sum over those samples.
    sums: Vec<f64>,
}

impl CurvePoint {
    /// Each number's mean over the point's samples.
    pub fn mean(&self) -> Vec<f64> {
        self.sums.iter().map(|s| s / self.count as f64).collect()
    }
}

impl Curve {
    /// An empty curve of samples of `width` numbers.
    pub fn new(width: usize) -> Self {
        Curve { width, span: 1, points: Vec::new() }
    }

    /// Adds a sample of `width` numbers at `x` (missing numbers count as 0, extra ones are
    /// ignored).
    pub fn push(&mut self, x: u64, values: &[f32]) {
        match self.points.last_mut() {
            Some(p) if p.count < self.span => {
                p.end = x;
                p.count += 1;
                p.sums.iter_mut().zip(values).for_each(|(s, v)| *s += f64::from(*v));
            }
            _ => {
                if self.points.len() >= MAX_CURVE_POINTS {
                    self.merge_pairs();
                }
                let mut sums = vec![0.0; self.width];
                sums.iter_mut().zip(values).for_each(|(s, v)| *s = f64::from(*v));
                self.points.push(CurvePoint { end: x, count: 1, sums });
            }
        }
    }

    /// Merges neighbours pairwise (every point is full when this is called): half the points,
    /// twice the span.
    fn merge_pairs(&mut self) {
        self.points = self
            .points
            .chunks(2)
            .map(|pair| {
                let mut p = pair[0].clone();
                for q in &pair[1..] {
                    (p.end, p.count) = (q.end, p.count + q.count);
                    p.sums.iter_mut().zip(&q.sums).for_each(|(s, t)| *s += t);
                }
                p
            })
            .collect();
        self.span *= 2;
    }

    /// The points, in order.
    pub fn points(&self) -> &[CurvePoint] {
        &self.points
    }

    /// Numbers per sample.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Samples per point (the last may hold fewer).
    pub fn span(&self) -> u64 {
        self.span
    }

    /// Samples pushed.
    pub fn samples(&self) -> u64 {
        self.points.iter().map(|p| p.count).sum()
    }
}

/// The serde form of a [`Curve`]: the points as base64 of records of `end` (u64), `count` (u64)
/// and `width` sums (f64), little-endian.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CurveForm {
    width: usize,
    span: u64,
    points: String,
}

impl From<Curve> for CurveForm {
    fn from(c: Curve) -> Self {
        let mut b = Vec::with_capacity(c.points.len() * (16 + 8 * c.width));
        for p in &c.points {
            b.extend_from_slice(&p.end.to_le_bytes());
            b.extend_from_slice(&p.count.to_le_bytes());
            p.sums.iter().for_each(|s| b.extend_from_slice(&s.to_le_bytes()));
        }
        CurveForm { width: c.width, span: c.span, points: packed::encode(&b) }
    }
}

impl TryFrom<CurveForm> for Curve {
    type Error = String;

    /// Refuses a curve that [`Curve::push`] cannot have built: a span that is not a power of
    /// two, too many points, a point of another count than the span (the last: 1 to the span),
    /// or points out of order.
    fn try_from(f: CurveForm) -> Result<Self, String> {
        let b = packed::decode(&f.points)?;
        let record = 16 + 8 * f.width;
        if !b.len().is_multiple_of(record) {
            return Err(format!("a curve of {} bytes is not whole {record}-byte points", b.len()));
        }
        if !f.span.is_power_of_two() || b.len() / record > MAX_CURVE_POINTS {
            return Err(format!("a curve of span {} and {} points", f.span, b.len() / record));
        }
        let u64_at = |c: &[u8]| u64::from_le_bytes(c[..8].try_into().unwrap_or([0; 8]));
        let points: Vec<CurvePoint> = b
            .chunks_exact(record)
            .map(|c| CurvePoint {
                end: u64_at(&c[0..8]),
                count: u64_at(&c[8..16]),
                sums: c[16..].chunks_exact(8).map(|s| f64::from_le_bytes(s.try_into().unwrap_or([0; 8]))).collect(),
            })
            .collect();
        let last = points.len().saturating_sub(1);
        let counts_fit =
            points.iter().enumerate().all(|(i, p)| p.count == f.span || (i == last && (1..f.span).contains(&p.count)));
        if !counts_fit || points.windows(2).any(|w| w[0].end > w[1].end) {
            return Err(format!("a curve of span {} whose points do not fit it", f.span));
        }
        Ok(Curve { width: f.width, span: f.span, points })
    }
}

/// The finished episodes of a run as it keeps them: how many, the last [`RECENT_EPISODES`], and
/// the learning curve (the mean return over spans of episodes, x = episodes finished).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    /// The last [`RECENT_EPISODES`] episodes, oldest first.
    #[serde(with = "packed::episodes")]
    recent: VecDeque<Episode>,
    /// The return of every episode, downsampled.
    curve: Curve,
}

impl Default for EpisodeRecord {
    fn default() -> Self {
        EpisodeRecord { recent: VecDeque::with_capacity(RECENT_EPISODES), curve: Curve::new(1) }
    }
}

impl EpisodeRecord {
    /// Adds `finished`, in order, while fewer than `cap` episodes are recorded; returns how many
    /// it took (the first ones).
    pub fn add(&mut self, finished: &[Episode], cap: u64) -> usize {
        let room = cap.saturating_sub(self.count());
        let taken = finished.len().min(usize::try_from(room).unwrap_or(usize::MAX));
        for e in &finished[..taken] {
            if self.recent.len() == RECENT_EPISODES {
                self.recent.pop_front();
            }
            self.recent.push_back(e.clone());
            let x = self.count() + 1;
            self.curve.push(x, &[e.ret]);
        }
        taken
    }

    /// Episodes finished.
    pub fn count(&self) -> u64 {
        self.curve.samples()
    }

    /// The last [`RECENT_EPISODES`] episodes (fewer at the start), oldest first.
    pub fn recent(&self) -> &VecDeque<Episode> {
        &self.recent
    }

    /// Mean return of the last [`RECENT_EPISODES`] episodes (0 when there are none): the same
    /// number as [`recent_mean`](super::recent_mean) of every episode.
    pub fn recent_return(&self) -> f32 {
        let n = self.recent.len();
        if n == 0 { 0.0 } else { self.recent.iter().map(|e| e.ret).sum::<f32>() / n as f32 }
    }

    /// The learning curve: mean return per point, x = episodes finished.
    pub fn curve(&self) -> &Curve {
        &self.curve
    }

    /// Why this record cannot be one [`add`](Self::add) built, with episodes of fewer than
    /// `tasks` tasks.
    pub(super) fn inconsistency(&self, tasks: usize) -> Option<String> {
        let want = usize::try_from(self.count()).unwrap_or(usize::MAX).min(RECENT_EPISODES);
        if self.curve.width() != 1 || self.recent.len() != want {
            return Some(format!(
                "{} recent episodes and a curve of width {} for {} episodes",
                self.recent.len(),
                self.curve.width(),
                self.count()
            ));
        }
        self.recent.iter().any(|e| e.task >= tasks).then(|| format!("a task index beyond the {tasks} tasks"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean of 0..n-style samples `from..=to` (1-based sample numbers, value = number).
    fn mean_of(from: u64, to: u64) -> f64 {
        (from..=to).map(|x| x as f64).sum::<f64>() / (to - from + 1) as f64
    }

    #[test]
    fn a_curve_keeps_at_most_its_points_and_the_means_of_equal_spans() {
        let mut c = Curve::new(1);
        for x in 1..=2500u64 {
            c.push(x, &[x as f32]);
            assert!(c.points().len() <= MAX_CURVE_POINTS, "{x}");
        }
        // Merged at the 1001st sample (span 2) and at the 2001st (span 4).
        assert_eq!((c.span(), c.samples(), c.points().len()), (4, 2500, 625));
        for (i, p) in c.points().iter().enumerate() {
            let from = 4 * i as u64 + 1;
            assert_eq!((p.end, p.count), (from + 3, 4));
            assert_eq!(p.mean(), vec![mean_of(from, from + 3)]);
        }
        // One more sample starts a point of its own.
        c.push(2501, &[1.0]);
        assert_eq!((c.points().len(), c.points()[625].count, c.points()[625].end), (626, 1, 2501));
    }

    #[test]
    fn a_curve_read_back_mid_run_goes_on_as_the_original() {
        let (mut whole, mut part) = (Curve::new(2), Curve::new(2));
        for x in 0..3000u64 {
            let v = [(x as f32).sin(), x as f32 * 0.5];
            whole.push(x / 3, &v);
            part.push(x / 3, &v);
            if x == 1234 {
                part = serde_json::from_str(&serde_json::to_string(&part).unwrap()).unwrap();
            }
        }
        assert_eq!(part, whole);
    }

    #[test]
    fn curves_that_push_cannot_build_are_refused() {
        let mut c = Curve::new(1);
        (1..=5).for_each(|x| c.push(x, &[1.0]));
        let form = serde_json::to_value(&c).unwrap();
        let with = |key: &str, v: serde_json::Value| {
            let mut f = form.clone();
            f[key] = v;
            serde_json::from_value::<Curve>(f).unwrap_err().to_string()
        };
        // Span 1 with 5 points is fine; with span 2 the full points would hold 2 samples.
        assert!(serde_json::from_value::<Curve>(form.clone()).is_ok());
        assert!(with("span", 2.into()).contains("do not fit"), "{}", with("span", 2.into()));
        assert!(with("span", 3.into()).contains("span 3"));
        assert!(with("width", 2.into()).contains("not whole"));
        assert!(with("points", "!!".into()).contains("base64"));
        let mut long = Curve::new(1);
        (0..MAX_CURVE_POINTS as u64).for_each(|x| long.push(x, &[0.0]));
        let mut f = serde_json::to_value(&long).unwrap();
        let more = packed::decode(f["points"].as_str().unwrap()).unwrap();
        f["points"] = packed::encode(&[&more[..], &more[..24]].concat()).into();
        assert!(serde_json::from_value::<Curve>(f).unwrap_err().to_string().contains("1001 points"));
    }

    #[test]
    fn a_record_keeps_the_count_the_last_episodes_and_its_cap() {
        let eps: Vec<Episode> = (0..250).map(|i| Episode { task: i % 2, ret: i as f32 * 0.1, length: 3 }).collect();
        let mut r = EpisodeRecord::default();
        assert_eq!(r.recent_return(), 0.0);
        assert_eq!(r.add(&eps[..200], 150), 150, "up to the cap");
        assert_eq!(r.add(&eps[150..], 150), 0);
        assert_eq!(r.add(&eps[150..], u64::MAX), 100);
        assert_eq!(r.count(), 250);
        assert!(r.recent().iter().eq(&eps[150..]));
        assert_eq!(r.recent_return(), super::super::recent_mean(&eps, RECENT_EPISODES));
        assert_eq!(r.inconsistency(2), None);
        assert!(r.inconsistency(1).unwrap().contains("task index"));
    }
}
