// Correlation kernels (forward, fused dual-head forward, both gradients), written once and
// compiled twice by correlation.cpp: plain (portable x86-64 / any CPU) and, on x86, with
// AVX2+FMA enabled; the caller picks at run time. Included inside a namespace: no #includes
// here, everything comes from correlation.cpp.

// Copies `row` (length W) into the middle of `padded`, or zeros when `row` is null.
template <typename acc_t, typename scalar_t>
void fill_padded_row(acc_t* padded, const scalar_t* row, const CorrelationGeometry& g) {
  std::fill(padded, padded + g.padded_width(), acc_t(0));
  if (row != nullptr) std::copy(row, row + g.width, padded + g.reach());
}

// dst[k][x] += sum_{j < D} a[j][x] * b[k][x + b_offset[j]] for the kChannelBlock channels k and
// x in [0, W): one load of a[j][x] feeds all the channels, and x runs in chunks of kLanes held
// in registers across the D terms (j ascending: a fixed summation order).
constexpr int64_t kLanes = 16;

template <typename scalar_t>
inline void accumulate_channel_block(scalar_t* const* dst, const scalar_t* const* a,
                                     const scalar_t* const* b, const int64_t* b_offset,
                                     int64_t D, int64_t W) {
  static_assert(kChannelBlock == 4, "the loop below is written for 4 channels");
  int64_t x0 = 0;
  for (; x0 + kLanes <= W; x0 += kLanes) {
    scalar_t s0[kLanes], s1[kLanes], s2[kLanes], s3[kLanes];
    for (int64_t k = 0; k < kLanes; ++k) {
      s0[k] = dst[0][x0 + k];
      s1[k] = dst[1][x0 + k];
      s2[k] = dst[2][x0 + k];
      s3[k] = dst[3][x0 + k];
    }
    for (int64_t j = 0; j < D; ++j) {
      const scalar_t* aj = a[j] + x0;
      const scalar_t* b0 = b[0] + b_offset[j] + x0;
      const scalar_t* b1 = b[1] + b_offset[j] + x0;
      const scalar_t* b2 = b[2] + b_offset[j] + x0;
      const scalar_t* b3 = b[3] + b_offset[j] + x0;
      for (int64_t k = 0; k < kLanes; ++k) {
        const scalar_t v = aj[k];
        s0[k] += v * b0[k];
        s1[k] += v * b1[k];
        s2[k] += v * b2[k];
        s3[k] += v * b3[k];
      }
    }
    for (int64_t k = 0; k < kLanes; ++k) {
      dst[0][x0 + k] = s0[k];
      dst[1][x0 + k] = s1[k];
      dst[2][x0 + k] = s2[k];
      dst[3][x0 + k] = s3[k];
    }
  }
  for (int64_t x = x0; x < W; ++x) {
    for (int64_t c = 0; c < kChannelBlock; ++c) {
      scalar_t sum = dst[c][x];
      for (int64_t j = 0; j < D; ++j) sum += a[j][x] * b[c][b_offset[j] + x];
      dst[c][x] = sum;
    }
  }
}

// acc[j*W + x] += sum_{c < C} a[c][x] * f2[b, c, y + dy_i, x + dx_j] for one output row y and
// one displacement row i. `a` holds the C rows of f1 at y (already in acc_t). Channels are taken
// kChannelBlock at a time in a fixed order, so the sum order never depends on threading.
template <typename scalar_t, typename acc_t>
struct RowCorrelator {
  const CorrelationGeometry& g;
  std::vector<acc_t> padded;  // kChannelBlock zero-padded f2 rows

  explicit RowCorrelator(const CorrelationGeometry& geometry)
      : g(geometry), padded(kChannelBlock * geometry.padded_width()) {}

  void accumulate(acc_t* acc, const acc_t* const* a, const scalar_t* f2b, int64_t y,
                  int64_t i) {
    const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
    const int64_t PW = g.padded_width();
    const int64_t y2 = y + g.row_shift(i);
    if (y2 < 0 || y2 >= H) {
      // Every f2 sample is a padding zero: the sums are 0, or NaN where an f1 value is not
      // finite (as in the zero-padded reference), the same for all D displacements.
      for (int64_t x = 0; x < W; ++x) {
        acc_t z = acc_t(0);
        for (int64_t c = 0; c < C; ++c) z += a[c][x] * acc_t(0);
        for (int64_t j = 0; j < D; ++j) acc[j * W + x] += z;
      }
      return;
    }
    for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
      const int64_t nc = std::min(kChannelBlock, C - c0);
      for (int64_t k = 0; k < nc; ++k) {
        fill_padded_row(padded.data() + k * PW, f2b + (c0 + k) * g.plane() + y2 * W, g);
      }
      for (int64_t j = 0; j < D; ++j) {
        acc_t* __restrict__ accj = acc + j * W;
        const acc_t* s0 = padded.data() + g.column_offset(j);
        if (nc == kChannelBlock) {
          const acc_t* a0 = a[c0];
          const acc_t* a1 = a[c0 + 1];
          const acc_t* a2 = a[c0 + 2];
          const acc_t* a3 = a[c0 + 3];
          const acc_t* s1 = s0 + PW;
          const acc_t* s2 = s1 + PW;
          const acc_t* s3 = s2 + PW;
          for (int64_t x = 0; x < W; ++x) {
            accj[x] += a0[x] * s0[x] + a1[x] * s1[x] + a2[x] * s2[x] + a3[x] * s3[x];
          }
        } else {
          for (int64_t k = 0; k < nc; ++k) {
            const acc_t* ak = a[c0 + k];
            const acc_t* sk = s0 + k * PW;
            for (int64_t x = 0; x < W; ++x) accj[x] += ak[x] * sk[x];
          }
        }
      }
    }
  }
};

// Pointers to the C rows of f1 at row y, as acc_t: straight into f1 when scalar_t is acc_t,
// else converted into `storage` (bfloat16 -> float32 accumulation).
template <typename scalar_t, typename acc_t>
void f1_rows(const scalar_t* f1b, int64_t y, const CorrelationGeometry& g,
             std::vector<acc_t>& storage, std::vector<const acc_t*>& rows) {
  const int64_t C = g.channels, W = g.width;
  rows.resize(C);
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    for (int64_t c = 0; c < C; ++c) rows[c] = f1b + c * g.plane() + y * W;
  } else {
    storage.resize(C * W);
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* src = f1b + c * g.plane() + y * W;
      std::copy(src, src + W, storage.data() + c * W);
      rows[c] = storage.data() + c * W;
    }
  }
}

template <typename scalar_t>
void correlation_forward_kernel(const scalar_t* f1, const scalar_t* f2, scalar_t* out,
                                const CorrelationGeometry& g) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const acc_t norm = acc_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> correlator(g);
    std::vector<acc_t> acc(D * W), a_storage;
    std::vector<const acc_t*> a;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      f1_rows(f1 + b * C * g.plane(), y, g, a_storage, a);
      const scalar_t* f2b = f2 + b * C * g.plane();
      scalar_t* outb = out + b * D * D * g.plane();
      for (int64_t i = 0; i < D; ++i) {
        std::fill(acc.begin(), acc.end(), acc_t(0));
        correlator.accumulate(acc.data(), a.data(), f2b, y, i);
        for (int64_t j = 0; j < D; ++j) {
          scalar_t* dst = outb + (i * D + j) * g.plane() + y * W;
          const acc_t* accj = acc.data() + j * W;
          for (int64_t x = 0; x < W; ++x) dst[x] = scalar_t(accj[x] / norm);
        }
      }
    }
  });
}

// Fused dual-head cost volume (DESIGN 2.4): out = corr(f1, f2) * corr(m1, m2), each averaged
// over its own channels, in one pass over rows; `feature_cost` (may be null) receives corr(f1, f2)
// for the backward. Never forms the K*C product channels.
template <typename scalar_t>
void dual_head_correlation_kernel(const scalar_t* f1, const scalar_t* m1, const scalar_t* f2,
                                  const scalar_t* m2, scalar_t* out, scalar_t* feature_cost,
                                  const CorrelationGeometry& gf, const CorrelationGeometry& gm) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t D = gf.size(), W = gf.width, H = gf.height, C = gf.channels, K = gm.channels;
  const acc_t norm = acc_t(std::max<int64_t>(C, 1)) * acc_t(std::max<int64_t>(K, 1));
  const acc_t feature_norm = acc_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * (C + K) * W);
  at::parallel_for(0, gf.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> features(gf), masks(gm);
    std::vector<acc_t> acc_f(D * W), acc_m(D * W), fs, ms;
    std::vector<const acc_t*> a, am;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      f1_rows(f1 + b * C * gf.plane(), y, gf, fs, a);
      f1_rows(m1 + b * K * gm.plane(), y, gm, ms, am);
      for (int64_t i = 0; i < D; ++i) {
        std::fill(acc_f.begin(), acc_f.end(), acc_t(0));
        std::fill(acc_m.begin(), acc_m.end(), acc_t(0));
        features.accumulate(acc_f.data(), a.data(), f2 + b * C * gf.plane(), y, i);
        masks.accumulate(acc_m.data(), am.data(), m2 + b * K * gm.plane(), y, i);
        for (int64_t j = 0; j < D; ++j) {
          const int64_t offset = (b * D * D + i * D + j) * gf.plane() + y * W;
          const acc_t* fj = acc_f.data() + j * W;
          const acc_t* mj = acc_m.data() + j * W;
          scalar_t* dst = out + offset;
          for (int64_t x = 0; x < W; ++x) dst[x] = scalar_t(fj[x] * mj[x] / norm);
          if (feature_cost != nullptr) {
            scalar_t* fc = feature_cost + offset;
            for (int64_t x = 0; x < W; ++x) fc[x] = scalar_t(fj[x] / feature_norm);
          }
        }
      }
    }
  });
}

// grad_f1[b, c, y, x] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f2[b, c, y + dy_i, x + dx_j]
// Channels kChannelBlock at a time; a block's missing channels write to a scratch row.
template <typename scalar_t>
void correlation_grad_f1_kernel(const scalar_t* grad, const scalar_t* f2, scalar_t* grad_f1,
                                const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const int64_t PW = g.padded_width();
  const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  std::vector<int64_t> b_offset(D);
  for (int64_t j = 0; j < D; ++j) b_offset[j] = g.column_offset(j);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> padded(kChannelBlock * PW), scratch(W);
    std::vector<const scalar_t*> a(D);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* gb = grad + b * D * D * g.plane() + y * W;
      const scalar_t* f2b = f2 + b * C * g.plane();
      scalar_t* gf1b = grad_f1 + b * C * g.plane() + y * W;
      for (int64_t c = 0; c < C; ++c) std::fill(gf1b + c * g.plane(), gf1b + c * g.plane() + W, 0);
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y2 = y + g.row_shift(i);
        const bool inside = y2 >= 0 && y2 < H;
        for (int64_t j = 0; j < D; ++j) a[j] = gb + (i * D + j) * g.plane();
        for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
          scalar_t* dst[kChannelBlock];
          const scalar_t* rows[kChannelBlock];
          for (int64_t k = 0; k < kChannelBlock; ++k) {
            const int64_t c = c0 + k;
            const bool real = c < C;
            fill_padded_row(padded.data() + k * PW,
                            real && inside ? f2b + c * g.plane() + y2 * W : nullptr, g);
            dst[k] = real ? gf1b + c * g.plane() : scratch.data();
            rows[k] = padded.data() + k * PW;
          }
          accumulate_channel_block(dst, a.data(), rows, b_offset.data(), D, W);
        }
      }
      for (int64_t c = 0; c < C; ++c) {
        scalar_t* dst = gf1b + c * g.plane();
        for (int64_t x = 0; x < W; ++x) dst[x] /= norm;
      }
    }
  });
}

// grad_f2[b, c, y2, x2] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f1[b, c, y, x]
// with (y, x) = (y2 - dy_i, x2 - dx_j) inside the image. Gathered per output row of grad_f2.
template <typename scalar_t>
void correlation_grad_f2_kernel(const scalar_t* grad, const scalar_t* f1, scalar_t* grad_f2,
                                const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const int64_t PW = g.padded_width(), R = g.reach();
  const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  // x = x2 - dx_j sits at padded index R + x = x2 + (2R - column_offset(j)).
  std::vector<int64_t> offset(D);
  for (int64_t j = 0; j < D; ++j) offset[j] = 2 * R - g.column_offset(j);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> grad_rows(D * PW), f1_rows_padded(kChannelBlock * PW), scratch(W);
    std::vector<const scalar_t*> a(D);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y2 = row % H;
      const scalar_t* gb = grad + b * D * D * g.plane();
      const scalar_t* f1b = f1 + b * C * g.plane();
      scalar_t* gf2b = grad_f2 + b * C * g.plane() + y2 * W;
      for (int64_t c = 0; c < C; ++c) std::fill(gf2b + c * g.plane(), gf2b + c * g.plane() + W, 0);
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y = y2 - g.row_shift(i);
        if (y < 0 || y >= H) continue;
        for (int64_t j = 0; j < D; ++j) {
          fill_padded_row(grad_rows.data() + j * PW, gb + (i * D + j) * g.plane() + y * W, g);
          a[j] = grad_rows.data() + j * PW + offset[j];
        }
        for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
          scalar_t* dst[kChannelBlock];
          const scalar_t* rows[kChannelBlock];
          for (int64_t k = 0; k < kChannelBlock; ++k) {
            const int64_t c = c0 + k;
            const bool real = c < C;
            fill_padded_row(f1_rows_padded.data() + k * PW,
                            real ? f1b + c * g.plane() + y * W : nullptr, g);
            dst[k] = real ? gf2b + c * g.plane() : scratch.data();
            rows[k] = f1_rows_padded.data() + k * PW;
          }
          accumulate_channel_block(dst, a.data(), rows, offset.data(), D, W);
        }
      }
      for (int64_t c = 0; c < C; ++c) {
        scalar_t* dst = gf2b + c * g.plane();
        for (int64_t x = 0; x < W; ++x) dst[x] /= norm;
      }
    }
  });
}
