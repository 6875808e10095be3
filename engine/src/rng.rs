//! Every random number the engine draws comes from here: one generator type, the seeds of a run's
//! sub-runs ([`SubRun`]) and the named streams ([`Stream`]) that one seed is split into.
//!
//! A PPO run with seed `s` draws everything from `Stream::X.rng(s)` for its named streams `X`;
//! the phases of an acquisition and the experiment's transfers each get their own seed from
//! [`SubRun::seed`]. Both are disjoint by construction: a stream id and a sub-run index are a
//! kind tag in the top byte and an index below it, so no two names can meet (see the tests).
use rand::SeedableRng;

/// The seeded random number generator used everywhere in the engine.
pub type Rng = rand_chacha::ChaCha8Rng;

/// Bits of a stream id or sub-run index below the kind tag.
const INDEX_BITS: u32 = 56;
/// The largest index a [`Stream`] or [`SubRun`] can carry.
pub const MAX_INDEX: u64 = (1 << INDEX_BITS) - 1;

/// `tag` in the top byte, `index` below it; indices beyond [`MAX_INDEX`] are a bug of the caller.
fn tagged(tag: u64, index: u64) -> u64 {
    assert!(index <= MAX_INDEX, "random stream index {index} is beyond {MAX_INDEX}");
    (tag << INDEX_BITS) | index
}

/// A named stream of one seed: every use of randomness in a run has its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Environment slot `i` of a PPO run: its resets and the task of each episode.
    EnvSlot(u64),
    /// The actions a PPO run samples and its minibatch shuffles.
    Policy,
    /// The critic's initial parameters.
    CriticInit,
    /// The initial parameters of a new module (Algorithm 1).
    ModuleInit,
    /// Actions sampled during evaluation episodes (`prrd eval`).
    Evaluation,
    /// Environment resets of evaluation episodes (`prrd eval`).
    EvaluationEnv,
}

impl Stream {
    /// The ChaCha stream id; 0 (the generator's default stream) is never one.
    pub fn id(self) -> u64 {
        match self {
            Stream::EnvSlot(i) => tagged(1, i),
            Stream::Policy => tagged(2, 0),
            Stream::CriticInit => tagged(3, 0),
            Stream::ModuleInit => tagged(4, 0),
            Stream::Evaluation => tagged(5, 0),
            Stream::EvaluationEnv => tagged(6, 0),
        }
    }

    /// The generator of this stream of `seed`.
    pub fn rng(self, seed: u64) -> Rng {
        let mut rng = Rng::seed_from_u64(seed);
        rng.set_stream(self.id());
        rng
    }
}

/// A sub-run of a seeded run, which gets a seed of its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SubRun {
    /// Phase `i` of an acquisition (Algorithm 2): the training of its module.
    AcquisitionPhase(u64),
    /// Method `k` (in the order of `TransferKind::ALL`) on the experiment's new task.
    Transfer(u64),
    /// Step `step` of evaluation episode `episode` (`prrd eval` against a server, which gets a
    /// seed per step); distinct for steps below 2^20 and episodes below 2^36.
    EvaluationStep {
        /// The episode, from 0.
        episode: u64,
        /// The step within the episode, from 0.
        step: u64,
    },
}

impl SubRun {
    /// The sub-run's seed, derived from the run's `seed`.
    pub fn seed(self, seed: u64) -> u64 {
        let k = match self {
            // Tag 0: the seeds acquisitions have always had (job checkpoints keep fitting).
            SubRun::AcquisitionPhase(i) => tagged(0, i),
            SubRun::Transfer(k) => tagged(1, k),
            SubRun::EvaluationStep { episode, step } => tagged(2, ((episode << 20) | (step & 0xF_FFFF)) & MAX_INDEX),
        };
        phase_seed(seed, k)
    }
}

/// A distinct, reproducible seed for sub-run `k` of a run seeded with `seed`: distinct `k` give
/// distinct seeds (a bijection of `k` for each `seed`). Prefer a named [`SubRun`].
pub fn phase_seed(seed: u64, k: u64) -> u64 {
    // SplitMix64 step: decorrelates neighbouring seeds. The golden-ratio constant is odd, so
    // `k -> z` is one to one, and so is the finaliser.
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(k.wrapping_add(1)));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    fn named_streams(slots: u64) -> Vec<Stream> {
        let mut all =
            vec![Stream::Policy, Stream::CriticInit, Stream::ModuleInit, Stream::Evaluation, Stream::EvaluationEnv];
        all.extend((0..slots).map(Stream::EnvSlot));
        all
    }

    #[test]
    fn streams_are_disjoint() {
        let streams = named_streams(10_000);
        let ids: HashSet<u64> = streams.iter().map(|s| s.id()).collect();
        assert_eq!(ids.len(), streams.len(), "two named streams share an id");
        assert!(!ids.contains(&0), "the default stream is nobody's");
        // Every (seed, stream) pair is distinct: the seeds derived for sub-runs differ from each
        // other and from the run seeds, and the streams of one seed differ (above). Checked
        // pair by pair for the experiment's sub-runs, every named stream and the first 10,000
        // slots.
        let mut seeds = HashSet::new();
        for run in 0..10u64 {
            seeds.insert(run);
            let evaluation =
                (0..3).flat_map(|episode| (0..200).map(move |step| SubRun::EvaluationStep { episode, step }));
            let subs = (0..3).map(SubRun::AcquisitionPhase).chain((0..4).map(SubRun::Transfer)).chain(evaluation);
            for sub in subs {
                assert!(seeds.insert(sub.seed(run)), "{sub:?} of run {run} repeats a seed");
            }
        }
        let experiment: Vec<u64> = (0..10u64)
            .flat_map(|run| {
                (0..3).map(SubRun::AcquisitionPhase).chain((0..4).map(SubRun::Transfer)).map(move |s| s.seed(run))
            })
            .collect();
        let pairs: HashSet<(u64, u64)> =
            experiment.iter().flat_map(|seed| streams.iter().map(move |s| (*seed, s.id()))).collect();
        assert_eq!(pairs.len(), experiment.len() * streams.len());
    }

    #[test]
    fn streams_draw_different_numbers() {
        use rand::Rng as _;
        let firsts: HashSet<u64> = named_streams(64).iter().map(|s| s.rng(7).random::<u64>()).collect();
        assert_eq!(firsts.len(), 5 + 64);
        assert_eq!(Stream::Policy.rng(7).random::<u64>(), Stream::Policy.rng(7).random::<u64>());
    }

    #[test]
    fn acquisition_phase_seeds_are_unchanged() {
        // Acquisition jobs checkpointed before the streams were named resume with these seeds.
        for (seed, i) in [(0u64, 0u64), (3, 1), (u64::MAX, 2)] {
            assert_eq!(SubRun::AcquisitionPhase(i).seed(seed), phase_seed(seed, i));
        }
        assert_eq!(phase_seed(0, 0), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    #[should_panic(expected = "beyond")]
    fn an_index_beyond_the_tag_is_refused() {
        let _ = Stream::EnvSlot(MAX_INDEX + 1).id();
    }
}
