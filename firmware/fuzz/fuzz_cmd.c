/* libFuzzer target: arbitrary bytes as serial input lines to the command layer, with the scheduler running on
 * a simulated clock in between. Checks: one bounded reply per non-empty line, no crash/UB (ASan/UBSan), and
 * the hard output limits (LED pulse <= 5 ms, edge gap, duty <= 50 %, edges in time order) whatever is sent. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include "bb_num.h"
#include "host_plat.h"

static void check_edges(void)
{
    uint32_t last_on = 0, last_w = 0;
    int have = 0;
    for (int i = 0; i < H_nedges; i++) {
        if (i && bb_tdiff(H_edges[i].t, H_edges[i - 1].t) < 0) abort();
        if (H_edges[i].ch != 1 || !H_edges[i].level) continue;
        int j = i + 1;
        while (j < H_nedges && H_edges[j].ch != 1) j++;
        if (j >= H_nedges) break;
        uint32_t on = H_edges[i].t, w = H_edges[j].t - on;
        if (w > BB_LED_WIDTH_ABS_MAX_TICKS) abort();
        if (have) {
            uint32_t since = on - last_on;
            if (since < last_w + BB_MIN_EDGE_GAP_TICKS) abort();
            if ((uint64_t)last_w * 1000 > (uint64_t)BB_LED_DUTY_MAX * since) abort();
        }
        have = 1; last_on = on; last_w = w;
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static bb_cmd_t c;
    char line[BB_MAX_LINE + 1];
    host_reset();
    bb_cmd_init(&c, &H_S);
    size_t n = 0;
    for (size_t i = 0; i <= size; i++) {
        uint8_t b = i < size ? data[i] : '\n';
        if (b == '\n' || b == '\r') {
            line[n] = 0;
            H_out_len = 0;
            H_out[0] = 0;
            uint8_t r = bb_cmd_line(&c, line);
            /* at most one response line, only when there are responses, and bounded */
            size_t len = strlen(H_out);
            if (r ? (!len || H_out[len - 1] != '\n' || memchr(H_out, '\n', len - 1)) : len) abort();
            if (len > (size_t)r * BB_UNIT_REPLY_MAX) abort();
            n = 0;
            host_run_until(H_now + (uint32_t)(b == '\r' ? 30000 : 3000));
            if (H_nedges > H_MAX_EDGES - 1000) break;
            continue;
        }
        if (n < BB_MAX_LINE) line[n++] = b ? (char)b : (char)0x7f;
    }
    host_run_until(H_now + 400000);
    check_edges();
    /* the number parser on the raw input too */
    char num[64];
    size_t k = size < sizeof num - 1 ? size : sizeof num - 1;
    memcpy(num, data, k);
    num[k] = 0;
    int64_t v;
    for (uint8_t u = 0; u < 3; u++) bb_parse_number(num, u, 2, 6, u == 0, &v);
    return 0;
}
