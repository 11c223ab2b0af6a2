#!/usr/bin/env python3
"""Weights without the convex upsampling of some refinement stages.

A convex stage's last convolution gives 11 channels: the residual, a gate and 9 neighbour
logits (`gousm_model::ops::convex_refine`). Cutting it to its first output channel and turning
`convex_upsample` off in the network JSON leaves the paper's stage, bilinear upsampling plus
that residual: the function the stage computes with its gate at 0. How the default weights
lost the convex pass of their full-resolution stage (`model/weights/README.md`): it cost 5.5 ms
of int8 forward at 1248x384 and changed D1 by less than the noise.

Usage: python3 model/weights/tools/drop_convex.py IN.safetensors OUT.safetensors STAGES
STAGES: 1-based refinement stages, comma separated (e.g. 3). Reads IN.json, writes OUT.json.
The safetensors container is read and written here (header length, JSON header, raw tensor
bytes), so no package is needed.
"""
import json
import struct
import sys


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, dst = sys.argv[1], sys.argv[2]
    stages = [int(s) for s in sys.argv[3].split(',')]
    raw = open(src, 'rb').read()
    (n,) = struct.unpack('<Q', raw[:8])
    header = json.loads(raw[8:8 + n])
    data = raw[8 + n:]
    meta = header.pop('__metadata__', None)
    cfg = json.load(open(src.rsplit('.', 1)[0] + '.json'))
    for s in stages:
        if not cfg['refine'][s - 1].get('convex_upsample'):
            sys.exit(f'{src}: refinement stage {s} has no convex upsampling')
    out, blobs, off = {}, [], 0
    for name in sorted(header, key=lambda k: header[k]['data_offsets'][0]):
        t = header[name]
        a, b = t['data_offsets']
        blob, shape = data[a:b], t['shape']
        if any(name.startswith(f'refine{s}.conv_out.') for s in stages):
            blob, shape = blob[:len(blob) // shape[0]], [1] + shape[1:]
        out[name] = {'dtype': t['dtype'], 'shape': shape,
                     'data_offsets': [off, off + len(blob)]}
        blobs.append(blob)
        off += len(blob)
    if meta is not None:
        out['__metadata__'] = meta
    h = json.dumps(out).encode()
    h += b' ' * ((8 - len(h) % 8) % 8)
    with open(dst, 'wb') as f:
        f.write(struct.pack('<Q', len(h)) + h + b''.join(blobs))
    for s in stages:
        cfg['refine'][s - 1]['convex_upsample'] = False
    with open(dst.rsplit('.', 1)[0] + '.json', 'w') as f:
        json.dump(cfg, f, indent=2)


if __name__ == '__main__':
    main()
