// mosmap's compiled core: the CPU hot loops of the sparse 4D conv (mos.sparse.conv, mos.sparse.kernel_map).
//
// A kernel map stores the positive half of a submanifold conv's slots as pairs src -> dst (slot k's at
// bounds[k]:bounds[k + 1], both ascending); slot K-1-k holds the same pairs swapped. The conv kernels walk
// the output rows in tiles small enough to stay in cache, each tile taking every slot's pairs that write
// into it, so no two threads write one row and every output row is written from one tile pass.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <thread>
#include <tuple>
#include <utility>
#include <type_traits>
#include <vector>

namespace nb = nanobind;
using i64 = std::int64_t;

template <typename T, int D>
using Array = nb::ndarray<T, nb::ndim<D>, nb::c_contig, nb::device::cpu>;

namespace {

template <typename A>
inline i64 dim(const A &a, int axis) {
    return static_cast<i64>(a.shape(axis));
}

constexpr i64 kTileRows = 4096;

// More threads than this are never started (torch's count is passed in; a huge one would fail to spawn).
constexpr int kMaxThreads = 256;

// f(first, last) on `parts` contiguous shares of [0, n), one thread each (the caller runs the first). An
// exception in any share is rethrown here after every thread has joined.
template <typename F>
void parallel_shares(int parts, i64 n, F &&f) {
    parts = static_cast<int>(std::max<i64>(1, std::min<i64>({parts, n, kMaxThreads})));
    std::vector<std::exception_ptr> errors(parts);
    auto share = [&](int t) {
        try {
            f(n * t / parts, n * (t + 1) / parts);
        } catch (...) {
            errors[t] = std::current_exception();
        }
    };
    std::vector<std::thread> pool;
    try {
        for (int t = 1; t < parts; ++t) pool.emplace_back(share, t);
    } catch (...) {  // could not start a thread: the caller runs the shares that have none
        for (int t = static_cast<int>(pool.size()) + 1; t < parts; ++t) share(t);
    }
    share(0);
    for (auto &thread : pool) thread.join();
    for (auto &error : errors)
        if (error) std::rethrow_exception(error);
}

// Raises unless a submanifold map stores at most one slot of each mirrored pair (k, K-1-k) and not the centre:
// the kernels write a stored slot's pairs both ways, and give each pair of slots to one thread.
void check_half(const char *name, const i64 *bounds, i64 slots) {
    for (i64 k = 0; k <= slots / 2; ++k) {
        const bool own = bounds[k] < bounds[k + 1], mirror = bounds[slots - 1 - k] < bounds[slots - k];
        if ((own && mirror) || (k == slots / 2 && slots % 2 && own))
            throw nb::value_error((std::string(name) + ": a mirrored map stores one slot of each pair k, K-1-k and "
                                                       "not the centre")
                                      .c_str());
    }
}

// Raises unless bounds (slots + 1,) ascend from 0 to the pair count and every pair's rows are in range: the
// kernels below index with them unchecked.
void check_pairs(const char *name, const i64 *src, const i64 *dst, i64 pairs, const i64 *bounds, i64 slots,
                 i64 src_rows, i64 dst_rows) {
    bool ok = bounds[0] == 0 && bounds[slots] == pairs;
    for (i64 k = 0; ok && k < slots; ++k) ok = bounds[k] <= bounds[k + 1];
    for (i64 p = 0; ok && p < pairs; ++p) ok = src[p] >= 0 && src[p] < src_rows && dst[p] >= 0 && dst[p] < dst_rows;
    if (!ok)
        throw nb::value_error((std::string(name) + ": bounds must ascend from 0 to the pair count and every pair "
                               "must name rows of the input and output")
                                  .c_str());
}

#if defined(__AVX2__) && defined(__FMA__)
constexpr bool kSizedKernels = true;

// acc[g] (NV vectors of 8) += row[g] (CIN,) @ w (CIN rows of `stride` floats, NV vectors from the start), G
// rows at once: each weight load feeds G rows, and G * NV = 8 independent sums hide the FMA latency.
template <int CIN, int NV, int G>
inline void add_products(const float *const *row, const float *w, i64 stride, __m256 (&acc)[G][NV]) {
    for (int i = 0; i < CIN; ++i)
        for (int v = 0; v < NV; ++v) {
            __m256 wv = _mm256_loadu_ps(w + i * stride + 8 * v);
            asm("" : "+x"(wv));  // one load for the G rows: keeps GCC from folding it into each FMA
            for (int g = 0; g < G; ++g) acc[g][v] = _mm256_fmadd_ps(_mm256_broadcast_ss(row[g] + i), wv, acc[g][v]);
        }
}

// out[rows_out[q]] += x[rows_in[q]] @ w (CIN, COUT) for q in [p, end), G pairs at a time, on the output columns
// [C0, C0 + 8 NV); returns the first pair not done (fewer than G were left). Within a slot every output row
// appears once, so the G rows differ.
template <int CIN, int COUT, int C0, int NV, int G>
inline i64 accumulate_block(const float *x, const float *w, const i64 *rows_in, const i64 *rows_out, i64 p, i64 end,
                            float *out) {
    for (; p + G <= end; p += G) {
        __m256 acc[G][NV];
        const float *row[G];
        for (int g = 0; g < G; ++g) {
            row[g] = x + rows_in[p + g] * CIN;
            for (int v = 0; v < NV; ++v) acc[g][v] = _mm256_loadu_ps(out + rows_out[p + g] * COUT + C0 + 8 * v);
        }
        add_products<CIN, NV, G>(row, w + C0, COUT, acc);
        for (int g = 0; g < G; ++g)
            for (int v = 0; v < NV; ++v) _mm256_storeu_ps(out + rows_out[p + g] * COUT + C0 + 8 * v, acc[g][v]);
    }
    return p;
}

// The run for COUT a multiple of 8, in column blocks of at most four vectors from C0 on: G = 8 / NV pairs at a
// time, the last few one at a time.
template <int CIN, int COUT, int C0 = 0>
void accumulate_sized(const float *x, const float *w, const i64 *rows_in, const i64 *rows_out, i64 p, i64 end,
                      float *out) {
    constexpr int NV = std::min(4, (COUT - C0) / 8), G = 8 / NV;
    const i64 rest = accumulate_block<CIN, COUT, C0, NV, G>(x, w, rows_in, rows_out, p, end, out);
    accumulate_block<CIN, COUT, C0, NV, 1>(x, w, rows_in, rows_out, rest, end, out);
    if constexpr (C0 + 8 * NV < COUT) accumulate_sized<CIN, COUT, C0 + 8 * NV>(x, w, rows_in, rows_out, p, end, out);
}

// acc (cin, 8 NV) += sum over q in [p, end) of outer(x[rows_x[q]], g[rows_g[q]]), four pairs a step: each
// accumulator row is loaded and stored once for four products.
template <int NV>
void outer_sized(const float *x, const float *g, const i64 *rows_x, const i64 *rows_g, i64 p, i64 end, i64 cin,
                 float *acc) {
    constexpr int cout = 8 * NV;
    for (; p + 4 <= end; p += 4) {
        const float *xr[4], *gr[4];
        for (int q = 0; q < 4; ++q) {
            xr[q] = x + rows_x[p + q] * cin;
            gr[q] = g + rows_g[p + q] * cout;
        }
        for (i64 i = 0; i < cin; ++i) {
            const __m256 a0 = _mm256_broadcast_ss(xr[0] + i), a1 = _mm256_broadcast_ss(xr[1] + i);
            const __m256 a2 = _mm256_broadcast_ss(xr[2] + i), a3 = _mm256_broadcast_ss(xr[3] + i);
            float *row = acc + i * cout;
            for (int v = 0; v < NV; ++v) {
                __m256 sum = _mm256_mul_ps(a0, _mm256_loadu_ps(gr[0] + 8 * v));
                sum = _mm256_fmadd_ps(a1, _mm256_loadu_ps(gr[1] + 8 * v), sum);
                __m256 more = _mm256_mul_ps(a2, _mm256_loadu_ps(gr[2] + 8 * v));
                more = _mm256_fmadd_ps(a3, _mm256_loadu_ps(gr[3] + 8 * v), more);
                _mm256_storeu_ps(row + 8 * v, _mm256_add_ps(_mm256_loadu_ps(row + 8 * v), _mm256_add_ps(sum, more)));
            }
        }
    }
    for (; p < end; ++p) {
        const float *xr = x + rows_x[p] * cin, *gr = g + rows_g[p] * cout;
        for (i64 i = 0; i < cin; ++i) {
            const __m256 a = _mm256_broadcast_ss(xr + i);
            for (int v = 0; v < NV; ++v)
                _mm256_storeu_ps(acc + i * cout + 8 * v,
                                 _mm256_fmadd_ps(a, _mm256_loadu_ps(gr + 8 * v), _mm256_loadu_ps(acc + i * cout + 8 * v)));
        }
    }
}
#else
constexpr bool kSizedKernels = false;

template <int CIN, int COUT>
void accumulate_sized(const float *, const float *, const i64 *, const i64 *, i64, i64, float *) {}

template <int NV>
void outer_sized(const float *, const float *, const i64 *, const i64 *, i64, i64, i64, float *) {}
#endif

// The same for channel counts known only at run time.
template <typename T>
void accumulate_any(const T *x, const T *w, const i64 *rows_in, const i64 *rows_out, i64 p, i64 end, T *out,
                    i64 cin, i64 cout) {
    for (; p < end; ++p) {
        const T *__restrict row = x + rows_in[p] * cin;
        T *__restrict acc = out + rows_out[p] * cout;
        for (i64 i = 0; i < cin; ++i) {
            const T xi = row[i];
            for (i64 o = 0; o < cout; ++o) acc[o] += xi * w[i * cout + o];
        }
    }
}

// out (N, Cout) = sum over slots k of the pairs' x[src] @ w[k] into out[dst]; `run(w, rows_in, rows_out, p, end)`
// accumulates one run of pairs. A submanifold map (`mirrored`) stores the positive half: slot K-1-k adds the same
// pairs swapped and the centre slot is the identity. The output rows go in tiles, each taking its run of every
// slot (both row lists ascend within a slot, and a slot writes a row at most once).
template <typename T, typename Run>
void conv_rows(const i64 *src, const i64 *dst, const i64 *bounds, i64 slots, bool mirrored, i64 n, i64 cin,
               i64 cout, const T *w, T *out, int threads, Run &&run) {
    const i64 center = slots / 2, last = slots - 1, matrix = cin * cout;
    parallel_shares(threads, n, [&](i64 first, i64 end) {
        std::vector<i64> identity(kTileRows);
        for (i64 low = first; low < end; low += kTileRows) {
            const i64 high = std::min(end, low + kTileRows);
            std::memset(out + low * cout, 0, sizeof(T) * (high - low) * cout);
            if (mirrored) {
                for (i64 r = low; r < high; ++r) identity[r - low] = r;
                run(w + center * matrix, identity.data(), identity.data(), 0, high - low);
            }
            for (i64 k = 0; k < slots; ++k) {
                const i64 start = bounds[k], stop = bounds[k + 1];
                if (start == stop) continue;
                const i64 *d0 = dst + start, *d1 = dst + stop, *s0 = src + start, *s1 = src + stop;
                run(w + k * matrix, src, dst, std::lower_bound(d0, d1, low) - dst, std::lower_bound(d0, d1, high) - dst);
                if (mirrored)
                    run(w + (last - k) * matrix, dst, src, std::lower_bound(s0, s1, low) - src,
                        std::lower_bound(s0, s1, high) - src);
            }
        }
    });
}

template <int CIN, int COUT>
struct Sized {};

// The channel pairs of MapMOS's MinkUNet14 (forward and the transposed grad_x pass) in float32 get kernels
// compiled for their sizes; any other pair or dtype runs the general loop.
using NetworkSizes = std::tuple<Sized<1, 8>, Sized<8, 8>, Sized<8, 16>, Sized<16, 8>, Sized<16, 16>, Sized<16, 32>, Sized<32, 16>, Sized<32, 32>, Sized<32, 64>, Sized<64, 32>, Sized<64, 64>, Sized<96, 64>, Sized<64, 96>, Sized<48, 32>, Sized<32, 48>, Sized<24, 16>, Sized<16, 24>>;

template <typename T, typename F, int... CIN, int... COUT>
bool dispatch_sized(i64 cin, i64 cout, F &&f, std::tuple<Sized<CIN, COUT>...>) {
    return ((cin == CIN && cout == COUT ? (f.template operator()<CIN, COUT>(), true) : false) || ...);
}

template <typename T>
void conv_pairs(Array<const T, 2> x, Array<const T, 3> w, Array<const i64, 1> src, Array<const i64, 1> dst,
                Array<const i64, 1> bounds, bool mirrored, Array<T, 2> out, int threads) {
    const i64 slots = dim(w, 0), cin = dim(w, 1), cout = dim(w, 2), n = dim(out, 0);
    if (dim(x, 1) != cin || (mirrored && dim(x, 0) != n) || dim(out, 1) != cout || dim(bounds, 0) != slots + 1 ||
        dim(src, 0) != dim(dst, 0))
        throw nb::value_error("conv_pairs: shapes of x, weight, pairs, bounds and out disagree");
    check_pairs("conv_pairs", src.data(), dst.data(), dim(src, 0), bounds.data(), slots, dim(x, 0), n);
    if (mirrored) check_half("conv_pairs", bounds.data(), slots);
    nb::gil_scoped_release release;
    const T *xs = x.data();
    auto rows = [&](auto &&run) {
        conv_rows<T>(src.data(), dst.data(), bounds.data(), slots, mirrored, n, cin, cout, w.data(), out.data(),
                     threads, run);
    };
    auto sized = [&]<int CIN, int COUT>() {
        rows([&](const T *wk, const i64 *in, const i64 *to, i64 p, i64 end) {
            if constexpr (std::is_same_v<T, float>) accumulate_sized<CIN, COUT>(xs, wk, in, to, p, end, out.data());
        });
    };
    if (kSizedKernels && std::is_same_v<T, float> && dispatch_sized<T>(cin, cout, sized, NetworkSizes{})) return;
    rows([&](const T *wk, const i64 *in, const i64 *to, i64 p, i64 end) {
        accumulate_any<T>(xs, wk, in, to, p, end, out.data(), cin, cout);
    });
}

// grad_w[k] += sum over slot k's pairs of outer(x[src], g[dst]), the mirrored slot outer(x[dst], g[src]);
// slots dealt round-robin to the threads, so each slot's two matrices have one writer.
template <typename T>
void weight_grad_pairs(Array<const T, 2> x, Array<const T, 2> g, Array<const i64, 1> src, Array<const i64, 1> dst,
                       Array<const i64, 1> bounds, Array<T, 3> grad_w, int threads) {
    const i64 slots = dim(grad_w, 0), cin = dim(grad_w, 1), cout = dim(grad_w, 2);
    if (dim(x, 1) != cin || dim(g, 1) != cout || dim(g, 0) != dim(x, 0) || dim(bounds, 0) != slots + 1 ||
        dim(src, 0) != dim(dst, 0))
        throw nb::value_error("weight_grad_pairs: shapes of x, grad, pairs, bounds and grad_w disagree");
    check_pairs("weight_grad_pairs", src.data(), dst.data(), dim(src, 0), bounds.data(), slots, dim(x, 0), dim(g, 0));
    check_half("weight_grad_pairs", bounds.data(), slots);
    nb::gil_scoped_release release;
    const T *xs = x.data(), *gs = g.data();
    const i64 *s = src.data(), *d = dst.data(), *b = bounds.data();
    T *gw = grad_w.data();
    auto outer = [&](const i64 *rows_x, const i64 *rows_g, i64 p, i64 end, T *__restrict acc) {
        if constexpr (std::is_same_v<T, float>) {
            if (kSizedKernels && cout % 8 == 0 && cout <= 96) {
                constexpr void (*sized[])(const float *, const float *, const i64 *, const i64 *, i64, i64, i64,
                                          float *) = {outer_sized<1>, outer_sized<2>, outer_sized<3>, outer_sized<4>,
                                                      outer_sized<5>, outer_sized<6>, outer_sized<7>, outer_sized<8>,
                                                      outer_sized<9>, outer_sized<10>, outer_sized<11>, outer_sized<12>};
                return sized[cout / 8 - 1](xs, gs, rows_x, rows_g, p, end, cin, acc);
            }
        }
        for (; p < end; ++p) {
            const T *__restrict xr = xs + rows_x[p] * cin;
            const T *__restrict gr = gs + rows_g[p] * cout;
            for (i64 i = 0; i < cin; ++i) {
                const T xi = xr[i];
                for (i64 o = 0; o < cout; ++o) acc[i * cout + o] += xi * gr[o];
            }
        }
    };
    const int parts = static_cast<int>(std::max<i64>(1, std::min<i64>(threads, slots)));
    parallel_shares(parts, parts, [&](i64 first, i64 end) {
        for (i64 t = first; t < end; ++t)
            for (i64 k = t; k < slots; k += parts) {
                if (b[k] == b[k + 1]) continue;
                outer(s, d, b[k], b[k + 1], gw + k * cin * cout);
                outer(d, s, b[k], b[k + 1], gw + (slots - 1 - k) * cin * cout);
            }
    });
}

// Slot of each key offset dz' z_step + dt' in a (dx, dy) column's window (dz' = dz + rz, dt' = dt + rt), -1 for
// offsets of no slot or of a slot outside the positive half.
std::vector<i64> window_slots(i64 dx, i64 dy, const i64 *radii, const i64 *sizes, i64 z_step) {
    const i64 rx = radii[0], ry = radii[1], rz = radii[2], rt = radii[3];
    std::vector<i64> slot_at(2 * rz * z_step + 2 * rt + 1, -1);
    for (i64 z = 0; z <= 2 * rz; ++z)
        for (i64 t = 0; t <= 2 * rt; ++t)
            if (dx != 0 || dy != 0 || z > rz || (z == rz && t > rt))
                slot_at[z * z_step + t] = (dx + rx) + sizes[0] * ((dy + ry) + sizes[1] * (z + sizes[2] * t));
    return slot_at;
}

// Growable (src, dst) list of one slot, written without a branch on whether a step found a pair: `at` is the
// next free pair, and a step that found none writes at 0 of the scratch list and leaves `at` alone.
struct PairList {
    std::vector<i64> rows{0, 0};  // (src, dst) interleaved
    i64 at = 0;
    void reserve_one() {
        if (2 * (at + 1) > static_cast<i64>(rows.size())) rows.resize(2 * rows.size());
    }
};

// The pairs src -> dst of every slot after the centre of an odd kernel on sorted packed keys, by a merge walk: one
// walk a (dx, dy) column of the positive half, the columns shared among the threads (a slot belongs to one column,
// so each list has one writer). Returns (2, P) int64 pairs, slot by slot, each slot's in the order of its dst row,
// and (K + 1,) bounds.
nb::tuple submanifold_pairs(Array<const i64, 1> keys, Array<const i64, 1> strides, Array<const i64, 1> radii,
                            Array<const i64, 1> sizes, Array<const i64, 2> columns, i64 slots, int threads) {
    if (dim(strides, 0) != 5 || dim(radii, 0) != 4 || dim(sizes, 0) != 4 || dim(columns, 1) != 2 || slots < 1)
        throw nb::value_error("submanifold_pairs: strides (5,), radii (4,), sizes (4,), columns (C, 2), slots >= 1");
    {
        const i64 *k = keys.data(), *r = radii.data(), *sz = sizes.data(), *cols = columns.data();
        bool ok = sz[0] * sz[1] * sz[2] * sz[3] == slots;
        for (int a = 0; ok && a < 4; ++a) ok = sz[a] >= 1 && sz[a] % 2 == 1 && r[a] == sz[a] / 2;
        for (i64 i = 0; ok && i < dim(keys, 0); ++i) ok = k[i] >= 0 && (i == 0 || k[i - 1] < k[i]);
        std::vector<std::pair<i64, i64>> seen;
        for (i64 c = 0; ok && c < dim(columns, 0); ++c) {
            seen.emplace_back(cols[2 * c], cols[2 * c + 1]);
            ok = std::abs(cols[2 * c]) <= r[0] && std::abs(cols[2 * c + 1]) <= r[1];
        }
        std::sort(seen.begin(), seen.end());
        ok = ok && std::adjacent_find(seen.begin(), seen.end()) == seen.end();
        if (!ok)
            throw nb::value_error("submanifold_pairs: keys must ascend strictly, sizes be odd with radii = sizes // 2 "
                                  "and slots their product, columns distinct and within the radii");
    }
    std::vector<PairList> lists(slots + 1);  // the last: the scratch list of offsets that are no slot
    i64 *bounds = new i64[slots + 1];
    i64 total = 0;
    {
        nb::gil_scoped_release release;
        const i64 n = dim(keys, 0), z_step = strides.data()[3];
        const i64 *k = keys.data(), *st = strides.data(), *r = radii.data(), *sz = sizes.data();
        const i64 *cols = columns.data();
        parallel_shares(threads, dim(columns, 0), [&](i64 first, i64 end) {
            for (i64 c = first; c < end; ++c) {
                const i64 dx = cols[2 * c], dy = cols[2 * c + 1];
                const i64 origin = dx * st[1] + dy * st[2] - r[2] * z_step - r[3];
                std::vector<i64> slot_at = window_slots(dx, dy, r, sz, z_step);
                std::replace(slot_at.begin(), slot_at.end(), i64{-1}, slots);
                const i64 reach = static_cast<i64>(slot_at.size()) - 1;
                PairList scratch;
                i64 j = 0;
                for (i64 i = 0; i < n; ++i) {
                    const i64 low = k[i] + origin;
                    while (j < n && k[j] < low) ++j;
                    for (i64 m = j; m < n && k[m] - low <= reach; ++m) {
                        const i64 slot = slot_at[k[m] - low];
                        PairList &list = slot == slots ? scratch : lists[slot];
                        list.reserve_one();
                        list.rows[2 * list.at] = m;
                        list.rows[2 * list.at + 1] = i;
                        list.at += slot != slots;
                    }
                }
            }
        });
        for (i64 slot = 0; slot < slots; ++slot) {
            bounds[slot] = total;
            total += lists[slot].at;
        }
        bounds[slots] = total;
    }
    i64 *pairs = new i64[2 * std::max<i64>(total, 1)];
    for (i64 slot = 0; slot < slots; ++slot)
        for (i64 p = 0; p < lists[slot].at; ++p) {
            pairs[bounds[slot] + p] = lists[slot].rows[2 * p];
            pairs[total + bounds[slot] + p] = lists[slot].rows[2 * p + 1];
        }
    auto owned = [](i64 *data, std::initializer_list<size_t> shape) {
        nb::capsule owner(data, [](void *p) noexcept { delete[] static_cast<i64 *>(p); });
        return nb::ndarray<nb::numpy, i64>(data, shape, owner);
    };
    return nb::make_tuple(owned(pairs, {2, static_cast<size_t>(total)}),
                          owned(bounds, {static_cast<size_t>(slots + 1)}));
}

// The sorted distinct values of non-negative int64 keys and each key's row among them (torch.unique with
// sorted=True, return_inverse=True), by a stable least-significant-digit radix argsort, 11 bits a pass, as many
// passes as the largest key needs.
nb::tuple unique_inverse(Array<const i64, 1> keys) {
    const i64 n = dim(keys, 0);
    const i64 *k = keys.data();
    i64 *inverse = new i64[std::max<i64>(n, 1)];
    std::vector<i64> order(n), buffer(n), distinct;
    {
        nb::gil_scoped_release release;
        i64 largest = 0;
        for (i64 i = 0; i < n; ++i) {
            if (k[i] < 0) largest = -1;
            if (largest >= 0) largest = std::max(largest, k[i]);
        }
        if (largest < 0) {
            delete[] inverse;
            nb::gil_scoped_acquire acquire;
            throw nb::value_error("unique_inverse: keys must be non-negative");
        }
        for (i64 i = 0; i < n; ++i) order[i] = i;
        constexpr int bits = 11, buckets = 1 << bits;
        std::vector<i64> counts(buckets);
        for (int shift = 0; shift < 63 && (largest >> shift) > 0; shift += bits) {
            std::fill(counts.begin(), counts.end(), 0);
            for (i64 i = 0; i < n; ++i) ++counts[(k[i] >> shift) & (buckets - 1)];
            i64 at = 0;
            for (auto &c : counts) at += std::exchange(c, at);
            for (i64 i = 0; i < n; ++i) buffer[counts[(k[order[i]] >> shift) & (buckets - 1)]++] = order[i];
            order.swap(buffer);
        }
        for (i64 i = 0; i < n; ++i) {
            const i64 key = k[order[i]];
            if (distinct.empty() || distinct.back() != key) distinct.push_back(key);
            inverse[order[i]] = static_cast<i64>(distinct.size()) - 1;
        }
    }
    i64 *values = new i64[std::max<size_t>(distinct.size(), 1)];
    std::copy(distinct.begin(), distinct.end(), values);
    auto owned = [](i64 *data, size_t size) {
        nb::capsule owner(data, [](void *p) noexcept { delete[] static_cast<i64 *>(p); });
        return nb::ndarray<nb::numpy, i64>(data, {size}, owner);
    };
    return nb::make_tuple(owned(values, distinct.size()), owned(inverse, static_cast<size_t>(n)));
}

}  // namespace

NB_MODULE(_core, m) {
    m.doc() = "mosmap's compiled sparse-conv kernels (see mos.sparse.conv and mos.sparse.kernel_map)";
    // Outputs are written in place: never converted to a temporary copy (the results would be lost).
    auto conv_args = [] {
        return std::make_tuple(nb::arg("x"), nb::arg("weight"), nb::arg("src"), nb::arg("dst"), nb::arg("bounds"),
                               nb::arg("mirrored"), nb::arg("out").noconvert(), nb::arg("threads"));
    };
    auto grad_args = [] {
        return std::make_tuple(nb::arg("x"), nb::arg("grad"), nb::arg("src"), nb::arg("dst"), nb::arg("bounds"),
                               nb::arg("grad_w").noconvert(), nb::arg("threads"));
    };
    std::apply([&](auto... a) { m.def("conv_pairs", &conv_pairs<float>, a...); }, conv_args());
    std::apply([&](auto... a) { m.def("conv_pairs", &conv_pairs<double>, a...); }, conv_args());
    std::apply([&](auto... a) { m.def("weight_grad_pairs", &weight_grad_pairs<float>, a...); }, grad_args());
    std::apply([&](auto... a) { m.def("weight_grad_pairs", &weight_grad_pairs<double>, a...); }, grad_args());
    m.def("unique_inverse", &unique_inverse, nb::arg("keys"));
    m.def("submanifold_pairs", &submanifold_pairs, nb::arg("keys"), nb::arg("strides"), nb::arg("radii"),
          nb::arg("sizes"), nb::arg("columns"), nb::arg("slots"), nb::arg("threads"));
}
