// Exact k nearest valid points of a panorama's grid cloud: an XLA:CPU custom call (XLA FFI).
//
// The same search as pcal_jax/knn.py's _select_neighbours_grid, one query at a time:
// the H x W grid is cut into tile_h x tile_w tiles with a bounding box of their valid points
// each; a query opens its tiles in order of the squared distance to their box (a lower bound
// for every point inside) and keeps its k nearest points so far: first the nearest box, then
// only the tiles whose bound is below the k-th distance found (times `margin`, so float
// rounding of a bound cannot end a search early), until the next bound is not below it. The result is the brute-force one, ties aside: a candidate replaces
// the current k-th only when strictly nearer, so of equal distances the first seen stays.
//
// Why a custom call: XLA:CPU's TopK is a single-threaded partial sort whose cost is mostly
// per row (BENCHMARKS.md, "the kNN, tried and not kept"); here a query's k best are a small
// array on the stack and most candidates are rejected by one compare.
//
// Buffers (leading batch dims ... are equal on every operand; vmap_method="broadcast_all"):
//   query (..., Q, 3) f32, ref (..., N, 3) f32 with N = height * width (row major),
//   ref_valid (..., N) pred  ->  idx (..., Q, k) s32, found (..., Q, k) pred.
// Empty slots (fewer than k valid references) have idx 0 and found false.
// Attributes: k, height, width, tile_h, tile_w (tile_h | height, tile_w | width), margin.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr int kMaxK = 64;

// The valid points of one cloud, tile-major (structure of arrays), with each tile's box.
struct TiledCloud {
  int num_tiles = 0;
  std::vector<int32_t> start;  // (num_tiles + 1) offsets into the point arrays
  std::vector<float> x, y, z;  // valid points, tile by tile, row major inside a tile
  std::vector<int32_t> id;     // their flat pixel index
  std::vector<float> lo_x, lo_y, lo_z, hi_x, hi_y, hi_z;  // boxes; empty tile: lo = +inf, hi = -inf
};

void BuildTiles(const float* ref, const bool* valid, int64_t height, int64_t width, int64_t tile_h,
                int64_t tile_w, TiledCloud* out) {
  const int64_t tiles_y = height / tile_h, tiles_x = width / tile_w;
  const int g = static_cast<int>(tiles_y * tiles_x);
  out->num_tiles = g;
  out->start.assign(g + 1, 0);
  for (auto* v : {&out->lo_x, &out->lo_y, &out->lo_z}) v->assign(g, kInf);
  for (auto* v : {&out->hi_x, &out->hi_y, &out->hi_z}) v->assign(g, -kInf);
  out->x.clear(); out->y.clear(); out->z.clear(); out->id.clear();
  for (int64_t ty = 0; ty < tiles_y; ++ty) {
    for (int64_t tx = 0; tx < tiles_x; ++tx) {
      const int t = static_cast<int>(ty * tiles_x + tx);
      for (int64_t r = ty * tile_h; r < (ty + 1) * tile_h; ++r) {
        for (int64_t c = tx * tile_w; c < (tx + 1) * tile_w; ++c) {
          const int64_t p = r * width + c;
          if (!valid[p]) continue;
          const float px = ref[3 * p], py = ref[3 * p + 1], pz = ref[3 * p + 2];
          out->x.push_back(px); out->y.push_back(py); out->z.push_back(pz);
          out->id.push_back(static_cast<int32_t>(p));
          out->lo_x[t] = std::min(out->lo_x[t], px); out->hi_x[t] = std::max(out->hi_x[t], px);
          out->lo_y[t] = std::min(out->lo_y[t], py); out->hi_y[t] = std::max(out->hi_y[t], py);
          out->lo_z[t] = std::min(out->lo_z[t], pz); out->hi_z[t] = std::max(out->hi_z[t], pz);
        }
      }
      out->start[t + 1] = static_cast<int32_t>(out->x.size());
    }
  }
}

// The gap between q and [lo, hi] along one axis: max(lo - q, q - hi, 0). With lo <= hi at most
// one difference is positive, so it is the sum of their positive parts, and the positive part
// (x + |x|) / 2 is exact and branch-free (the compiler vectorises it). An empty tile
// (lo = +inf, hi = -inf) gets +inf.
inline float Gap(float lo, float hi, float q) {
  const float below = lo - q, above = q - hi;
  return 0.5f * ((below + std::fabs(below)) + (above + std::fabs(above)));
}

// Scratch of one thread: the tiles' bounds, one tile's candidate distances, and index lists.
struct Scratch {
  std::vector<float> bound, dist;
  std::vector<int32_t> pass, tiles;
};

// A query's k nearest so far, ascending; a candidate enters only when strictly nearer than the
// k-th, so of equal distances the first seen stays.
struct Best {
  float d[kMaxK];
  int32_t i[kMaxK];
  int count = 0;

  void Insert(float dist, int32_t id, int k) {
    int s = count < k ? count++ : k - 1;  // the slot freed at the end
    while (s > 0 && dist < d[s - 1]) {
      d[s] = d[s - 1];
      i[s] = i[s - 1];
      --s;
    }
    d[s] = dist;
    i[s] = id;
  }
};

// Offers the points of tile t to `best`, in the tile's (row-major) order.
void OpenTile(const TiledCloud& cloud, int t, const float* q, int k, Scratch* scratch, Best* best) {
  const float qx = q[0], qy = q[1], qz = q[2];
  const int32_t first = cloud.start[t], size = cloud.start[t + 1] - first;
  const float* __restrict xs = cloud.x.data() + first;
  const float* __restrict ys = cloud.y.data() + first;
  const float* __restrict zs = cloud.z.data() + first;
  float* __restrict dist = scratch->dist.data();
  int32_t* __restrict pass = scratch->pass.data();
  for (int32_t p = 0; p < size; ++p) {  // vectorised
    const float dx = qx - xs[p], dy = qy - ys[p], dz = qz - zs[p];
    dist[p] = dx * dx + dy * dy + dz * dz;
  }
  int32_t p = 0;
  for (; p < size && best->count < k; ++p) best->Insert(dist[p], cloud.id[first + p], k);
  // The rest: the points nearer than the current k-th, gathered without branches (a compare per
  // point mispredicts often); each is checked again as the k-th shrinks.
  const float worst = best->count == k ? best->d[k - 1] : kInf;  // the tile may end before k
  int32_t passed = 0;
  for (; p < size; ++p) {
    pass[passed] = p;
    passed += dist[p] < worst;
  }
  for (int32_t j = 0; j < passed; ++j) {
    const float d = dist[pass[j]];
    if (d < best->d[k - 1]) best->Insert(d, cloud.id[first + pass[j]], k);
  }
}

// The k nearest valid points of `cloud` to q; writes k indices and found flags.
void SearchOne(const TiledCloud& cloud, const float* q, int k, float margin, Scratch* scratch, int32_t* idx,
               bool* found) {
  const float qx = q[0], qy = q[1], qz = q[2];
  const int g = cloud.num_tiles;
  float* __restrict bound = scratch->bound.data();
  {
    const float* __restrict lx = cloud.lo_x.data();
    const float* __restrict ly = cloud.lo_y.data();
    const float* __restrict lz = cloud.lo_z.data();
    const float* __restrict hx = cloud.hi_x.data();
    const float* __restrict hy = cloud.hi_y.data();
    const float* __restrict hz = cloud.hi_z.data();
    for (int t = 0; t < g; ++t) {  // vectorised: boxes are stored as arrays
      // An empty tile's gaps are +inf: its bound is +inf and it is never opened.
      const float gx = Gap(lx[t], hx[t], qx), gy = Gap(ly[t], hy[t], qy), gz = Gap(lz[t], hz[t], qz);
      bound[t] = gx * gx + gy * gy + gz * gz;
    }
  }
  Best best;
  // Tiles are opened in order of (bound, index). The first is the nearest box; after it, only
  // the tiles whose bound is below the k-th distance found can hold a nearer point.
  float nearest = kInf;
  for (int t = 0; t < g; ++t) nearest = std::min(nearest, bound[t]);  // vectorised
  if (nearest < kInf) {
    int t0 = 0;
    while (!(bound[t0] == nearest)) ++t0;
    OpenTile(cloud, t0, q, k, scratch, &best);
    bound[t0] = kInf;
    const float limit = best.count == k ? best.d[k - 1] * margin : kInf;
    int32_t* __restrict order = scratch->tiles.data();
    int listed = 0;
    for (int t = 0; t < g; ++t) {  // branch-free gather of the candidate tiles
      order[listed] = t;
      listed += bound[t] < limit;
    }
    for (int a = 1; a < listed; ++a) {  // insertion sort by (bound, index): a few tiles
      const int32_t t = order[a];
      int s = a;
      while (s > 0 && bound[t] < bound[order[s - 1]]) {
        order[s] = order[s - 1];
        --s;
      }
      order[s] = t;
    }
    for (int a = 0; a < listed; ++a) {
      const int32_t t = order[a];
      if (best.count == k && !(bound[t] < best.d[k - 1] * margin)) break;  // nor any later one
      OpenTile(cloud, t, q, k, scratch, &best);
    }
  }
  for (int j = 0; j < k; ++j) {
    idx[j] = j < best.count ? best.i[j] : 0;
    found[j] = j < best.count;
  }
}

int64_t Product(ffi::Span<const int64_t> dims, size_t from, size_t to) {
  int64_t n = 1;
  for (size_t i = from; i < to; ++i) n *= dims[i];
  return n;
}

ffi::Error GridKnnImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> query, ffi::Buffer<ffi::F32> ref,
                       ffi::Buffer<ffi::PRED> ref_valid, ffi::ResultBuffer<ffi::S32> idx,
                       ffi::ResultBuffer<ffi::PRED> found, int64_t k, int64_t height, int64_t width,
                       int64_t tile_h, int64_t tile_w, float margin) {
  const auto qd = query.dimensions(), rd = ref.dimensions(), vd = ref_valid.dimensions();
  const size_t rank = qd.size();
  if (rank < 2 || qd[rank - 1] != 3 || rd.size() != rank || rd[rank - 1] != 3 || vd.size() != rank - 1) {
    return ffi::Error::InvalidArgument("pcal_grid_knn: need query (..., Q, 3), ref (..., N, 3), ref_valid (..., N)");
  }
  for (size_t i = 0; i + 2 < rank; ++i) {
    if (qd[i] != rd[i] || qd[i] != vd[i]) {
      return ffi::Error::InvalidArgument("pcal_grid_knn: operands' batch dimensions differ");
    }
  }
  const int64_t n = rd[rank - 2];
  if (n != height * width || vd[rank - 2] != n) {
    return ffi::Error::InvalidArgument("pcal_grid_knn: ref has " + std::to_string(n) + " points, grid " +
                                       std::to_string(height) + "x" + std::to_string(width));
  }
  if (k < 1 || k > kMaxK || tile_h < 1 || tile_w < 1 || height % tile_h || width % tile_w) {
    return ffi::Error::InvalidArgument("pcal_grid_knn: bad k (1.." + std::to_string(kMaxK) + ") or tiles");
  }
  const int64_t batch = Product(qd, 0, rank - 2), num_query = qd[rank - 2];

  std::vector<TiledCloud> clouds(batch);
  for (int64_t b = 0; b < batch; ++b) {
    BuildTiles(ref.typed_data() + b * n * 3, ref_valid.typed_data() + b * n, height, width, tile_h, tile_w,
               &clouds[b]);
  }

  // Queries in blocks, served by this thread and the pool's others. The caller works through
  // the blocks too, so it never waits on a task that has not started; a task that starts after
  // the work is gone finds no block and touches only the shared counters it co-owns.
  const float* qs = query.typed_data();
  int32_t* out_idx = idx->typed_data();
  bool* out_found = found->typed_data();
  const int64_t total = batch * num_query;
  constexpr int64_t kBlock = 128;
  const int64_t num_blocks = (total + kBlock - 1) / kBlock;
  struct Shared {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
  };
  auto shared = std::make_shared<Shared>();
  const int gtiles = static_cast<int>((height / tile_h) * (width / tile_w));
  auto work = [=, &clouds](Shared* s) {
    Scratch scratch{std::vector<float>(gtiles), std::vector<float>(tile_h * tile_w),
                    std::vector<int32_t>(tile_h * tile_w), std::vector<int32_t>(gtiles)};
    for (;;) {
      const int64_t blk = s->next.fetch_add(1);
      if (blk >= num_blocks) return;
      const int64_t end = std::min(total, (blk + 1) * kBlock);
      for (int64_t i = blk * kBlock; i < end; ++i) {
        SearchOne(clouds[i / num_query], qs + 3 * i, static_cast<int>(k), margin, &scratch,
                  out_idx + i * k, out_found + i * k);
      }
      s->done.fetch_add(end - blk * kBlock);
    }
  };
  const int64_t helpers = std::min<int64_t>(std::max<int64_t>(pool.num_threads() - 1, 0), num_blocks - 1);
  for (int64_t h = 0; h < helpers; ++h) {
    pool.Schedule([shared, work]() { work(shared.get()); });
  }
  work(shared.get());
  while (shared->done.load() < total) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PcalGridKnn, GridKnnImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .Attr<int64_t>("k")
                                  .Attr<int64_t>("height")
                                  .Attr<int64_t>("width")
                                  .Attr<int64_t>("tile_h")
                                  .Attr<int64_t>("tile_w")
                                  .Attr<float>("margin"));
