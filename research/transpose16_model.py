"""A model of `transpose16` in learner/src/fused/kernels/bf16_pack.rs: the same sequence of
unpacks and lane shuffles, each instruction as Intel's intrinsics guide defines it, on 16
vectors of 16 32-bit words. It checks the order of the shuffles, not the CPU (the machine
that wrote them had no AVX-512). Run: python3 research/transpose16_model.py"""


def lanes(v):
    return [v[4 * l : 4 * l + 4] for l in range(4)]


def join(ls):
    return [x for lane in ls for x in lane]


def unpacklo_epi32(a, b):
    return join([[x[0], y[0], x[1], y[1]] for x, y in zip(lanes(a), lanes(b))])


def unpackhi_epi32(a, b):
    return join([[x[2], y[2], x[3], y[3]] for x, y in zip(lanes(a), lanes(b))])


def unpacklo_epi64(a, b):
    return join([[x[0], x[1], y[0], y[1]] for x, y in zip(lanes(a), lanes(b))])


def unpackhi_epi64(a, b):
    return join([[x[2], x[3], y[2], y[3]] for x, y in zip(lanes(a), lanes(b))])


def shuffle_i32x4(a, b, imm):
    x, y = lanes(a), lanes(b)
    return join([x[imm & 3], x[(imm >> 2) & 3], y[(imm >> 4) & 3], y[(imm >> 6) & 3]])


def transpose16(r):
    t = [None] * 16
    for p in range(8):
        t[2 * p] = unpacklo_epi32(r[2 * p], r[2 * p + 1])
        t[2 * p + 1] = unpackhi_epi32(r[2 * p], r[2 * p + 1])
    u = [None] * 16
    for g in range(4):
        lo01, hi01, lo23, hi23 = t[4 * g : 4 * g + 4]
        u[4 * g] = unpacklo_epi64(lo01, lo23)
        u[4 * g + 1] = unpackhi_epi64(lo01, lo23)
        u[4 * g + 2] = unpacklo_epi64(hi01, hi23)
        u[4 * g + 3] = unpackhi_epi64(hi01, hi23)
    out = [None] * 16
    for c in range(4):
        v0 = shuffle_i32x4(u[c], u[4 + c], 0x88)
        v1 = shuffle_i32x4(u[c], u[4 + c], 0xDD)
        v2 = shuffle_i32x4(u[8 + c], u[12 + c], 0x88)
        v3 = shuffle_i32x4(u[8 + c], u[12 + c], 0xDD)
        out[c] = shuffle_i32x4(v0, v2, 0x88)
        out[8 + c] = shuffle_i32x4(v0, v2, 0xDD)
        out[4 + c] = shuffle_i32x4(v1, v3, 0x88)
        out[12 + c] = shuffle_i32x4(v1, v3, 0xDD)
    return out


rows = [[(i, j) for j in range(16)] for i in range(16)]
out = transpose16(rows)
bad = [(i, j) for i in range(16) for j in range(16) if out[i][j] != (j, i)]
assert not bad, f"not a transpose at {bad[:4]}"
print("transpose16: word j of row i is word i of row j for all 256")
