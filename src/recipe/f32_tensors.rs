//! f32 tensors in safetensors files, the format of reward heads and of the embedding cache: one
//! place for their little-endian encoding and for the checks made when reading them back.

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

/// The little-endian bytes of `values`, as safetensors stores F32 data.
pub fn to_le_bytes<'a>(values: impl IntoIterator<Item = &'a f32>) -> Vec<u8> {
    values.into_iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A view of `bytes` (from [`to_le_bytes`]) as an F32 tensor of `shape`.
///
/// Panics if the byte count does not match the shape, which is a bug of the caller.
pub fn view(bytes: &[u8], shape: Vec<usize>) -> TensorView<'_> {
    TensorView::new(Dtype::F32, shape, bytes).expect("byte count matches the shape")
}

/// The shape and values of the F32 tensor `name`; the error says what is missing or wrong.
pub fn read(st: &SafeTensors, name: &str) -> Result<(Vec<usize>, Vec<f32>), String> {
    let t = st
        .tensor(name)
        .map_err(|_| format!("tensor {name:?} is missing"))?;
    if t.dtype() != Dtype::F32 {
        return Err(format!("tensor {name:?} is {:?}, not F32", t.dtype()));
    }
    let values = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok((t.shape().to_vec(), values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_round_trip_and_bad_ones_are_named() {
        let values = [1.5f32, -2.0, 0.25, 8.0];
        let bytes = to_le_bytes(&values);
        let ints = [1u8, 2, 3, 4];
        let file = safetensors::serialize(
            [
                ("x", view(&bytes, vec![2, 2])),
                ("n", TensorView::new(Dtype::U8, vec![4], &ints).unwrap()),
            ],
            None,
        )
        .unwrap();
        let st = SafeTensors::deserialize(&file).unwrap();
        assert_eq!(read(&st, "x").unwrap(), (vec![2, 2], values.to_vec()));
        assert!(read(&st, "y").unwrap_err().contains("\"y\" is missing"));
        assert!(read(&st, "n").unwrap_err().contains("not F32"));
    }
}
