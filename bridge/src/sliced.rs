//! Publishing a remote envelope into the local `transitions` service in the actors' own
//! batch size.
//!
//! An actor host coalesces the batches of one actor into envelopes of up to 512 transitions.
//! Published whole, such an envelope would reach the replay server as one lump, and its rate
//! limiter, which admits a whole batch while inserts are allowed, would let remote
//! transitions in by the 512 where local ones come by the 64. Sliced, both come alike.

use alsac_common::wire::Transition;

/// Publishes `batch[from..]` with `publish`, `slice` transitions at a time (a `slice` of 0 is
/// taken as 1). On a failure: how far it got (every transition before that index is
/// published) and the error, so that a resend can start there.
pub(crate) fn publish_sliced<E>(
    batch: &[Transition],
    from: usize,
    slice: usize,
    mut publish: impl FnMut(&[Transition]) -> Result<u64, E>,
) -> Result<(), (usize, E)> {
    let mut at = from;
    while at < batch.len() {
        let end = at.saturating_add(slice.max(1)).min(batch.len());
        publish(&batch[at..end]).map_err(|e| (at, e))?;
        at = end;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(n: usize) -> Vec<Transition> {
        (0..n)
            .map(|i| Transition {
                reward: i as f32,
                ..Transition::default()
            })
            .collect()
    }

    #[test]
    fn an_envelope_goes_out_in_slices_of_the_batch_size_in_order() {
        let b = batch(200);
        let mut seen: Vec<Vec<f32>> = Vec::new();
        let r = publish_sliced(&b, 0, 64, |s| {
            seen.push(s.iter().map(|t| t.reward).collect());
            Ok::<u64, ()>(0)
        });
        assert_eq!(r, Ok(()));
        let lens: Vec<usize> = seen.iter().map(Vec::len).collect();
        assert_eq!(lens, vec![64, 64, 64, 8]);
        let all: Vec<f32> = seen.concat();
        assert_eq!(all, (0..200).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[test]
    fn a_failure_says_how_far_it_got_and_the_resend_stores_only_the_rest() {
        let b = batch(300);
        let mut stored: Vec<f32> = Vec::new();
        let mut calls = 0;
        let first = publish_sliced(&b, 0, 64, |s| {
            calls += 1;
            if calls == 3 {
                return Err("stopped");
            }
            stored.extend(s.iter().map(|t| t.reward));
            Ok(0)
        });
        assert_eq!(first, Err((128, "stopped")));
        let second = publish_sliced(&b, 128, 64, |s| {
            stored.extend(s.iter().map(|t| t.reward));
            Ok::<u64, &str>(0)
        });
        assert_eq!(second, Ok(()));
        assert_eq!(stored, (0..300).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[test]
    fn a_zero_slice_still_makes_progress() {
        let b = batch(3);
        let mut n = 0;
        assert_eq!(
            publish_sliced(&b, 0, 0, |_| {
                n += 1;
                Ok::<u64, ()>(0)
            }),
            Ok(())
        );
        assert_eq!(n, 3);
    }
}
