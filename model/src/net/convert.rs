//! Conversions between images / disparity maps and the network's tensors.

use crate::plane::DisparityMap;
use candle_core::{Device, Result, Tensor};
use image::RgbImage;

/// An RGB image as a (1, 3, H, W) f32 tensor in [0, 1] (the network's input).
pub fn rgb_to_tensor(img: &RgbImage, device: &Device) -> Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut v = vec![0f32; 3 * w * h];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            v[c * w * h + i] = p.0[c] as f32 * (1.0 / 255.0);
        }
    }
    Tensor::from_vec(v, (1, 3, h, w), device)
}

/// The first item of a (B, 1, H, W) disparity tensor as a map.
pub fn tensor_to_disparity(t: &Tensor) -> Result<DisparityMap> {
    let (_, c, h, w) = t.dims4()?;
    if c != 1 {
        candle_core::bail!("disparity tensor has {c} channels, expected 1");
    }
    let v: Vec<f32> = t
        .narrow(0, 0, 1)?
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1()?;
    DisparityMap::from_vec(w, h, v).ok_or_else(|| candle_core::Error::Msg("disparity size".into()))
}
