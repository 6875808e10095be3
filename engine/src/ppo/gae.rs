//! Generalised advantage estimation (Schulman et al. 2016).
use super::rollout::Buffer;

/// Generalised advantage estimation over a step-major buffer; `last_values` are V(s_T). Rows
/// that are not valid (a remote game that detached) get advantage 0 and cut the trace: the
/// valid step before them bootstraps from the value of the observation it led to, as a
/// truncated episode does.
pub(super) fn gae(
    buf: &Buffer,
    last_values: &[f32],
    n: usize,
    t_len: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let mut adv = vec![0.0f32; n * t_len];
    for (e, &bootstrap) in last_values.iter().enumerate().take(n) {
        let mut last = 0.0f32;
        for t in (0..t_len).rev() {
            let row = t * n + e;
            if !buf.valid[row] {
                last = 0.0;
                continue;
            }
            let next_v = if t + 1 == t_len { bootstrap } else { buf.values[row + n] };
            let live = 1.0 - buf.dones[row];
            let delta = buf.rewards[row] + gamma * next_v * live - buf.values[row];
            last = delta + gamma * lambda * live * last;
            adv[row] = last;
        }
    }
    let ret = adv.iter().zip(&buf.values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_a_hand_computation() {
        // One environment, two steps: rewards 1 and 2, values 0.5 and 1, an episode end after
        // the second step; bootstrap value 7 (unused: the episode ended).
        let mut buf = Buffer::new(2, 1, 0, 1, false);
        buf.rewards = vec![1.0, 2.0];
        buf.values = vec![0.5, 1.0];
        buf.dones = vec![0.0, 1.0];
        let (adv, ret) = gae(&buf, &[7.0], 1, 2, 0.9, 0.5);
        // delta1 = 2 - 1 = 1; delta0 = 1 + 0.9 * 1 - 0.5 = 1.4; adv0 = 1.4 + 0.45 * 1 = 1.85.
        assert!((adv[1] - 1.0).abs() < 1e-6 && (adv[0] - 1.85).abs() < 1e-6, "{adv:?}");
        assert!((ret[0] - 2.35).abs() < 1e-6 && (ret[1] - 2.0).abs() < 1e-6, "{ret:?}");
        // Without the episode end, the last step bootstraps from 7.
        buf.dones = vec![0.0, 0.0];
        let (adv, _) = gae(&buf, &[7.0], 1, 2, 0.9, 0.5);
        assert!((adv[1] - (2.0 + 0.9 * 7.0 - 1.0)).abs() < 1e-5, "{adv:?}");
        // A game that detached before the second step: the first is cut off there and
        // bootstraps from the value of the observation it led to (1), the second counts nothing.
        buf.valid = vec![true, false];
        let (adv, _) = gae(&buf, &[7.0], 1, 2, 0.9, 0.5);
        assert_eq!(adv[1], 0.0);
        assert!((adv[0] - (1.0 + 0.9 * 1.0 - 0.5)).abs() < 1e-6, "{adv:?}");
    }
}
