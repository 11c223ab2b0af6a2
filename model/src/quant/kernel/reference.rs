//! The scalar reference every path is tested against.

use super::ConvShape;

/// Direct definition of the quantised convolution (no packing, no indirection): the reference
/// every path is tested against. `w` in `[cout][cin][kd][kh][kw]` order; padding is the value
/// `zp` (real zero). Returns `[m][cout]`.
pub fn conv_reference_i32(shape: &ConvShape, input: &[u8], zp: u8, w: &[i8]) -> Vec<i32> {
    let [od, oh, ow] = shape.output();
    let [id, ih, iw] = shape.input;
    let [kd, kh, kw] = shape.kernel;
    let cp = shape.cin_pad();
    let mut out = vec![0i32; shape.m() * shape.cout];
    let mut m = 0;
    for b in 0..shape.batch {
        for z in 0..od {
            for y in 0..oh {
                for x in 0..ow {
                    for n in 0..shape.cout {
                        let mut s = 0i32;
                        for c in 0..shape.cin {
                            for td in 0..kd {
                                for ty in 0..kh {
                                    for tx in 0..kw {
                                        let iz = (z * shape.stride[0] + td * shape.dilation[0])
                                            as isize
                                            - shape.pad[0] as isize;
                                        let iy = (y * shape.stride[1] + ty * shape.dilation[1])
                                            as isize
                                            - shape.pad[1] as isize;
                                        let ix = (x * shape.stride[2] + tx * shape.dilation[2])
                                            as isize
                                            - shape.pad[2] as isize;
                                        let a = if iz < 0
                                            || iy < 0
                                            || ix < 0
                                            || iz >= id as isize
                                            || iy >= ih as isize
                                            || ix >= iw as isize
                                        {
                                            zp
                                        } else {
                                            let p = (((b * id + iz as usize) * ih + iy as usize)
                                                * iw
                                                + ix as usize)
                                                * cp
                                                + c;
                                            input[p]
                                        };
                                        let wv = w
                                            [(((n * shape.cin + c) * kd + td) * kh + ty) * kw + tx];
                                        s += (a as i32 - zp as i32) * wv as i32;
                                    }
                                }
                            }
                        }
                        out[m * shape.cout + n] = s;
                    }
                    m += 1;
                }
            }
        }
    }
    out
}
