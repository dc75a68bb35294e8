//! Reading an ensemble's Q-values, once for every caller: the greedy action (ties to the lower
//! index, as every policy breaks them), the greedy action among allowed ones, and the mean and
//! population variance across heads (the UBRL rule's σ²).

/// Q-values of every head for every action at one state: `q[head][action]`.
pub type QTable<'a> = &'a [Vec<f32>];

/// The first index of the largest value (0 for an empty slice).
pub fn argmax(v: &[f32]) -> usize {
    (0..v.len()).fold(0, |b, a| if v[a] > v[b] { a } else { b })
}

/// The argmax over the actions whose bit is set in `allowed` (ties to the lower index), if any.
pub fn argmax_allowed(v: &[f32], allowed: u16) -> Option<usize> {
    (0..v.len())
        .filter(|&a| allowed >> a & 1 == 1)
        .fold(None, |b: Option<usize>, a| match b {
            Some(b) if v[b] >= v[a] => Some(b),
            _ => Some(a),
        })
}

/// Mean and population variance of one value across heads (f32, summed in head order).
pub fn head_mean_var(values: impl ExactSizeIterator<Item = f32> + Clone) -> (f32, f32) {
    let n = values.len() as f32;
    let mean = values.clone().sum::<f32>() / n;
    let var = values.map(|x| (x - mean).powi(2)).sum::<f32>() / n;
    (mean, var)
}

/// Mean and variance across heads of Q(s, a).
pub fn mean_var(q: QTable, a: usize) -> (f32, f32) {
    head_mean_var(q.iter().map(|h| h[a]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_breaks_ties_low() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0]), 1);
        assert_eq!(argmax(&[]), 0);
        assert_eq!(argmax_allowed(&[5.0, 3.0, 3.0], 0b110), Some(1));
        assert_eq!(argmax_allowed(&[5.0, 3.0], 0), None);
    }

    #[test]
    fn mean_and_population_variance_across_heads() {
        let q = vec![vec![0.0, 1.0], vec![1.0, 1.0]];
        assert_eq!(mean_var(&q, 0), (0.5, 0.25));
        assert_eq!(mean_var(&q, 1), (1.0, 0.0));
    }
}
