//! The camera image a perception model takes: `[rows][cols][3]` bytes, row-major, RGB, of the
//! size in its `config.json` (`image_hw`); with `stack_previous` the previous frame is
//! interleaved after the current one, channel by channel, giving 6 channels.

/// Stacks `previous` after `current` along the channel axis: pixel `i` of `out` is
/// `current[i] ++ previous[i]` (6 bytes).
///
/// # Panics
/// When `previous` is not as long as `current`, or `out` not twice as long.
pub fn stack_frames(current: &[u8], previous: &[u8], out: &mut [u8]) {
    assert_eq!(previous.len(), current.len(), "frames of different sizes");
    assert_eq!(out.len(), 2 * current.len(), "output is not two frames long");
    for (o, (c, p)) in
        out.chunks_exact_mut(6).zip(current.chunks_exact(3).zip(previous.chunks_exact(3)))
    {
        o[..3].copy_from_slice(c);
        o[3..].copy_from_slice(p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacking_interleaves_channels() {
        let cur = [1u8, 1, 1, 3, 3, 3];
        let prev = [2u8, 2, 2, 4, 4, 4];
        let mut out = [0u8; 12];
        stack_frames(&cur, &prev, &mut out);
        assert_eq!(out, [1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4]);
    }
}
