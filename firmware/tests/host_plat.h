#ifndef HOST_PLAT_H
#define HOST_PLAT_H
#include "bb_cmd.h"
#define H_MAX_EDGES 200000
typedef struct { uint32_t t; uint8_t ch, level; } host_edge_t;
extern bb_sched_t H_S;
extern uint32_t H_now;
extern int H_saves;
extern bb_settings_t H_saved;
extern host_edge_t H_edges[H_MAX_EDGES];
extern int H_nedges;
extern char H_out[4096];
extern size_t H_out_len;
int host_step(uint32_t until);
void host_run_until(uint32_t t);
void host_reset(void);
#endif
