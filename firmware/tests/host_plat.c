/* Host implementation of the platform hooks: a simulated clock and ideal (zero-latency) compare units.
 * Used by the unit tests and the fuzzer; the real ones are in src/main.c. */
#include "host_plat.h"
#include <string.h>

bb_sched_t H_S;
uint32_t H_now;
int H_saves;
bb_settings_t H_saved;
host_edge_t H_edges[H_MAX_EDGES];
int H_nedges;
char H_out[4096];
size_t H_out_len;

void bb_plat_lock(void) {}
void bb_plat_unlock(void) {}
uint32_t bb_plat_now(void) { return H_now; }
void bb_plat_start(void) { bb_sched_start(&H_S, H_now); H_S.ch[0].rearm = H_S.ch[1].rearm = 0; }
int16_t bb_plat_save(const bb_settings_t *s) { H_saved = *s; H_saves++; return 0; }
void bb_plat_wait_opc(void) { while (H_S.running && (H_S.pending_dirty || H_S.stop_req || H_S.flash_req)) { if (!host_step(0xFFFFFFFFu)) break; } }

uint8_t bb_plat_selftest(void) { return 0; }
void bb_plat_write(const char *s)
{
    size_t n = strlen(s);
    if (H_out_len + n >= sizeof H_out) { H_out_len = 0; }   /* the fuzzer's output is only bounded, not kept */
    memcpy(H_out + H_out_len, s, n + 1);
    H_out_len += n;
}

/* Process the earliest pending edge if it is not later than `until`; returns 0 when none. */
int host_step(uint32_t until)
{
    int best = -1;
    for (int ch = 0; ch < 2; ch++) {
        if (H_S.ch[ch].state != BB_CH_ARMED) continue;
        if (best < 0 || bb_tdiff(H_S.ch[ch].t, H_S.ch[best].t) < 0) best = ch;
    }
    if (best < 0 || bb_tdiff(H_S.ch[best].t, until) > 0) return 0;
    bb_chan_t *c = &H_S.ch[best];
    if (bb_tdiff(c->t, H_now) < 0) return -1;    /* an edge in the past: a scheduling bug */
    H_now = c->t;
    if (H_nedges < H_MAX_EDGES) { H_edges[H_nedges].t = c->t; H_edges[H_nedges].ch = (uint8_t)best; H_edges[H_nedges].level = c->level; H_nedges++; }
    bb_sched_edge_done(&H_S, (uint8_t)best);
    bb_sched_plan(&H_S);
    H_S.ch[0].rearm = H_S.ch[1].rearm = 0;
    return 1;
}

void host_run_until(uint32_t t)
{
    while (host_step(t) > 0) {}
    if (bb_tdiff(t, H_now) > 0) H_now = t;
}

void host_reset(void) { bb_sched_init(&H_S); H_now = 12345; H_nedges = 0; H_saves = 0; }
