/* cablepose_serve.h: the packets of `cablepose serve` (protocol version 1), for C and C++ clients.
 *
 * Every field is little-endian and the structs are packed (no padding); on a little-endian host
 * (x86, ARM in its usual mode) a packet is the struct's bytes. Channel order: l1..ln (m),
 * sigma1..sigman (rad), roll, pitch, yaw (rad), m = 2n + 3 <= 32. Times in s; NaN = none.
 * The description of every field and of the server's rules is docs/serve.md.
 */
#ifndef CABLEPOSE_SERVE_H
#define CABLEPOSE_SERVE_H

#include <stdint.h>
#include <string.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CPS_VERSION 1
#define CPS_MAX_CHANNELS 32
#define CPS_DEFAULT_PORT 5710
#define CPS_REQUEST_MAGIC "CPMS"
#define CPS_REPLY_MAGIC "CPPO"
#define CPS_REQ_RESET 1u /* request flag: restart the estimator from its initial guess */

#pragma pack(push, 1)
typedef struct {
    char magic[4];        /* "CPMS" */
    uint16_t version;     /* CPS_VERSION */
    uint16_t n_channels;  /* m */
    uint64_t seq;         /* strictly increasing */
    double t;             /* sample time of the readings, s */
    double t_control;     /* instant to predict the pose to, s; NaN: t */
    uint32_t valid;       /* bit j: channel j holds a reading */
    uint32_t flags;       /* CPS_REQ_RESET */
} cps_request_header;     /* followed by m doubles: the values in channel order */

typedef struct {
    char magic[4];        /* "CPPO" */
    uint16_t version;
    uint8_t status;       /* CPS_STATUS_* */
    uint8_t n_channels;
    uint64_t seq;         /* the seq of the request it answers */
    double t_pose;        /* instant the pose is for, s */
    double horizon;       /* t_pose minus the time the solved readings describe, s */
    double solve_time;    /* receipt to reply on the server, s */
    uint16_t iterations;
    uint16_t reserved;
    uint32_t flags;       /* CPS_FLAG_* bits */
    uint32_t used;        /* bit j: channel j entered the solve */
    uint32_t dropped;     /* bit j: channel j was read but not used */
    double pose[6];       /* x, y, z (m), roll, pitch, yaw (rad), R = Rz(yaw) Ry(pitch) Rx(roll); NaN if none */
    double cov[21];       /* covariance in the tangent [omega (rad), v (m)], upper triangle row by row */
} cps_reply;
#pragma pack(pop)

#define CPS_REQUEST_HEADER_SIZE 40
#define CPS_REPLY_SIZE 272
#define CPS_REQUEST_SIZE(m) (CPS_REQUEST_HEADER_SIZE + 8 * (m))

#if defined(__STDC_VERSION__) && __STDC_VERSION__ >= 201112L
_Static_assert(sizeof(cps_request_header) == CPS_REQUEST_HEADER_SIZE, "request header must be 40 bytes");
_Static_assert(sizeof(cps_reply) == CPS_REPLY_SIZE, "reply must be 272 bytes");
#endif

/* status codes (cps_reply.status) */
enum {
    CPS_STATUS_ITC5_RESIDUALS = 0, CPS_STATUS_ITC4_RESIDUAL_NORM = 1, CPS_STATUS_ITC3_GRADIENT = 2,
    CPS_STATUS_ITC2_STEP = 3, CPS_STATUS_ITC1_MAX_ITERATIONS = 4, CPS_STATUS_TOO_FEW_MEASUREMENTS = 5,
    CPS_STATUS_RANK_DEFICIENT = 6, CPS_STATUS_INVALID_GEOMETRY = 7, CPS_STATUS_NONFINITE_MEASUREMENT = 8,
    CPS_STATUS_DIVERGED = 9, CPS_STATUS_SOLVER_ERROR = 10, CPS_STATUS_IMPLAUSIBLE = 11,
    CPS_STATUS_POORLY_DETERMINED = 12, CPS_STATUS_SMOOTHED = 13, CPS_STATUS_PRIOR_ONLY = 14,
    CPS_STATUS_BRIDGED = 15, CPS_STATUS_REJECTED = 16,
    CPS_STATUS_BUDGET_EXCEEDED = 32, CPS_STATUS_OUT_OF_ORDER = 33, CPS_STATUS_INTERNAL_ERROR = 34,
    CPS_STATUS_SUPERSEDED = 35
};

/* a solution of the readings (ITCs 2-5, or the window's smoothed): the pose is trustworthy */
static inline int cps_status_ok(uint8_t s) { return s <= 3 || s == CPS_STATUS_SMOOTHED; }

/* reply flag bits (cps_reply.flags) */
enum {
    CPS_FLAG_RESEEDED = 1u << 0, CPS_FLAG_DROPPED = 1u << 1, CPS_FLAG_FAULT = 1u << 2, CPS_FLAG_SUSPECT = 1u << 3,
    CPS_FLAG_NO_REDUNDANCY = 1u << 4, CPS_FLAG_BUDGET = 1u << 5, CPS_FLAG_COMPENSATED = 1u << 6,
    CPS_FLAG_PREDICTED = 1u << 7, CPS_FLAG_HELD = 1u << 8, CPS_FLAG_LATE = 1u << 9, CPS_FLAG_DUPLICATE = 1u << 10,
    CPS_FLAG_STD_INFLATED = 1u << 11, CPS_FLAG_IMPLAUSIBLE = 1u << 12, CPS_FLAG_WARMING_UP = 1u << 13,
    CPS_FLAG_WINDOW = 1u << 14
};

/* Fill buf (at least CPS_REQUEST_SIZE(m) bytes) with a request; a value is valid when it is
 * not NaN. Returns the packet size. Little-endian hosts only (checked by cps_little_endian()). */
static inline int cps_little_endian(void) { const uint16_t one = 1; return *(const uint8_t *)&one == 1; }

static inline size_t cps_encode_request(unsigned char *buf, uint64_t seq, double t, double t_control,
                                        const double *values, int m, uint32_t flags) {
    cps_request_header h;
    memcpy(h.magic, CPS_REQUEST_MAGIC, 4);
    h.version = CPS_VERSION;
    h.n_channels = (uint16_t)m;
    h.seq = seq;
    h.t = t;
    h.t_control = t_control;
    h.valid = 0;
    for (int j = 0; j < m; j++)
        if (values[j] == values[j]) h.valid |= 1u << j;
    h.flags = flags;
    memcpy(buf, &h, sizeof h);
    memcpy(buf + sizeof h, values, 8 * (size_t)m);
    return CPS_REQUEST_SIZE(m);
}

/* Copy a received datagram into *r; 0 on success, -1 if it is not a version-1 reply. */
static inline int cps_decode_reply(const unsigned char *buf, size_t len, cps_reply *r) {
    if (len != CPS_REPLY_SIZE) return -1;
    memcpy(r, buf, CPS_REPLY_SIZE);
    if (memcmp(r->magic, CPS_REPLY_MAGIC, 4) != 0 || r->version != CPS_VERSION) return -1;
    return 0;
}

/* covariance entry (i, j) of the 6x6 from the upper triangle */
static inline double cps_cov(const cps_reply *r, int i, int j) {
    if (i > j) { int k = i; i = j; j = k; }
    return r->cov[i * 6 - i * (i - 1) / 2 + (j - i)];
}

#ifdef __cplusplus
}
#endif
#endif /* CABLEPOSE_SERVE_H */
