#define BB_PROTOCOL_TABLES
#include "bb_cmd.h"
#include "bb_num.h"
#include <string.h>

#define HDR_MAX 40      /* longest header of the spec, with terminator */
#define PATH_MAX 24     /* compound-command path ("TRIG:") */

static int upc(char ch) { return (ch >= 'a' && ch <= 'z') ? ch - 32 : ch; }

static uint8_t ieq(const char *a, const char *b, uint8_t n)
{
    for (uint8_t i = 0; i < n; i++) if (upc(a[i]) != upc(b[i])) return 0;
    return 1;
}

static char *cat(char *d, const char *s) { while (*s) *d++ = *s++; *d = 0; return d; }

/* short form of a header ("TRIGger:FREQuency" -> "TRIG:FREQ") */
static void short_form(char *out, const char *hdr)
{
    for (; *hdr; hdr++) if (!(*hdr >= 'a' && *hdr <= 'z')) *out++ = *hdr;
    *out = 0;
}

static void cmd_header(uint8_t id, char *buf, uint8_t n) { bb_strlcpy_P(buf, bb_pgm_ptr(&bb_cmds[id].header), n); }

static void cmd_short(uint8_t id, char *out)
{
    char hdr[HDR_MAX];
    cmd_header(id, hdr, sizeof hdr);
    short_form(out, hdr);
}

/* Does input header `in` (len n, no '?') match spec `spec` (long form with the short form in capitals)? */
static uint8_t header_match(const char *spec, const char *in, uint8_t n)
{
    uint8_t i = 0;
    if (n && in[0] == ':') { in++; n--; }
    while (*spec) {
        const char *se = spec;
        uint8_t sl = 0, ss = 0;
        while (*se && *se != ':') { if (!(*se >= 'a' && *se <= 'z')) ss = (uint8_t)(sl + 1); se++; sl++; }
        uint8_t j = i;
        while (j < n && in[j] != ':') j++;
        uint8_t il = (uint8_t)(j - i);
        if (!((il == ss && ieq(spec, in + i, ss)) || (il == sl && ieq(spec, in + i, sl)))) return 0;
        spec = *se ? se + 1 : se;
        if (*se) { if (j >= n) return 0; i = (uint8_t)(j + 1); }
        else i = j;
    }
    return i == n;
}

static uint8_t find_header(const char *in, uint8_t n)
{
    char hdr[HDR_MAX];
    for (uint8_t i = 0; i < BB_CMD_COUNT; i++) {
        cmd_header(i, hdr, sizeof hdr);
        if (header_match(hdr, in, n)) return i;
    }
    return BB_CMD_COUNT;
}

void bb_cmd_init(bb_cmd_t *c, bb_sched_t *s)
{
    memset(c, 0, sizeof *c);
    c->sched = s;
}

static void error_message(char *out, int16_t code, uint8_t n)
{
    for (uint8_t i = 0; i < BB_N_ERRORS; i++)
        if (bb_pgm_i16(&bb_errors[i].code) == code) { bb_strlcpy_P(out, bb_pgm_ptr(&bb_errors[i].msg), n); return; }
    strncpy(out, "Error", n);
}

static void format_entry(char *out, int16_t code, const char *detail)
{
    char num[8];
    out = cat(out, bb_format_fixed(num, code, 0));
    out = cat(out, ",\"");
    error_message(out, code, 40);
    out += strlen(out);
    if (detail && *detail) { *out++ = ';'; out = cat(out, detail); }
    cat(out, "\"");
}

/* IEEE 488.2 event status bit of an SCPI error code */
static uint8_t esr_bit(int16_t code)
{
    if (code <= -100 && code > -200) return BB_ESR_CME;
    if (code <= -200 && code > -300) return BB_ESR_EXE;
    if (code <= -400 && code > -500) return BB_ESR_QYE;
    if (code == -500) return BB_ESR_PON;
    return BB_ESR_DDE;
}

void bb_cmd_push_error(bb_cmd_t *c, int16_t code, const char *detail)
{
    c->esr |= esr_bit(code);
    if (c->nerr >= BB_ERROR_QUEUE) {          /* SCPI: the newest entry becomes -350 */
        c->err[BB_ERROR_QUEUE - 1].code = BB_E_QUEUE_OVERFLOW;
        c->err[BB_ERROR_QUEUE - 1].detail[0] = 0;
        return;
    }
    bb_err_t *e = &c->err[c->nerr++];
    e->code = code;
    e->detail[0] = 0;
    if (detail) { strncpy(e->detail, detail, sizeof e->detail - 1); e->detail[sizeof e->detail - 1] = 0; }
}

/* bb_cmd_push_error() with a detail string in flash */
static void push_error_P(bb_cmd_t *c, int16_t code, const char *detail_P)
{
    char d[BB_DETAIL_MAX];
    bb_strlcpy_P(d, detail_P, sizeof d);
    bb_cmd_push_error(c, code, d);
}

static uint8_t busy(bb_cmd_t *c)
{
    uint8_t b;
    bb_plat_lock();
    b = c->sched->running && (c->sched->pending_dirty || c->sched->stop_req || c->sched->flash_req);
    bb_plat_unlock();
    return b;
}

void bb_cmd_poll(bb_cmd_t *c)
{
    if (c->opc_armed && !busy(c)) { c->opc_armed = 0; c->esr |= BB_ESR_OPC; }
}

/* error with the command's short form (and an optional note) as detail */
static void fail_cmd(bb_cmd_t *c, int16_t code, uint8_t id, const char *note)
{
    char d[HDR_MAX + 24];
    cmd_short(id, d);
    if (note) { strcat(d, " "); bb_strcat_P(d, note); }
    d[BB_DETAIL_MAX - 1] = 0;
    bb_cmd_push_error(c, code, d);
}

/* unit conversion of a parameter type: SI value * mul * 10^exp -> firmware integer */
static void type_scale(uint8_t type, uint8_t *unit, uint8_t *mul, int8_t *exp10)
{
    *unit = BB_U_NONE; *mul = 1; *exp10 = 0;
    if (type == BB_T_TIME) { *unit = BB_U_TIME; *mul = 2; *exp10 = 6; }
    else if (type == BB_T_FREQUENCY) { *unit = BB_U_FREQ; *exp10 = 3; }
    else if (type == BB_T_FRACTION) { *exp10 = 3; }
}

static char *format_value(char *buf, uint8_t type, int64_t v)
{
    if (type == BB_T_TIME) return bb_format_ticks(buf, v);
    if (type == BB_T_FREQUENCY || type == BB_T_FRACTION) return bb_format_fixed(buf, v, 3);
    return bb_format_fixed(buf, v, 0);
}

/* "-222 range" detail: "LED:WIDT 0.0001..0.005" */
static void range_detail(char *d, uint8_t id)
{
    char num[24];
    cmd_short(id, d);
    uint8_t type = bb_pgm_u8(&bb_cmds[id].type);
    d += strlen(d);
    *d++ = ' ';
    d = cat(d, format_value(num, type, bb_pgm_i32(&bb_cmds[id].min)));
    d = cat(d, "..");
    cat(d, format_value(num, type, bb_pgm_i32(&bb_cmds[id].max)));
}

static uint8_t is_word(const char *p, const char *shortw, const char *longw)
{
    uint8_t n = (uint8_t)strlen(p);
    return (n == strlen(shortw) && ieq(p, shortw, n)) || (n == strlen(longw) && ieq(p, longw, n));
}

/* settings field of a command, as int64 (the table is generated from protocol.toml) */
static int64_t get_setting(const bb_cmd_t *c, const bb_settings_t *s, uint8_t id)
{
#define BB_GET(cmd, f, def, lo, hi, name) case cmd: return s->f;
    switch (id) {
    BB_SETTING_FIELDS(BB_GET)
    case BB_CMD_ESE: return c->ese;
    case BB_CMD_SRE: return c->sre;
    default: return 0;
    }
#undef BB_GET
}

static void set_setting(bb_settings_t *s, uint8_t id, int64_t v)
{
#define BB_SET(cmd, f, def, lo, hi, name) case cmd: s->f = (__typeof__(s->f))v; break;
    switch (id) {
    BB_SETTING_FIELDS(BB_SET)
    default: break;
    }
#undef BB_SET
}

static void apply(bb_cmd_t *c, uint8_t id, bb_settings_t *t)
{
    bb_check_t chk = bb_settings_validate(t);
    (void)id;
    if (chk.code) { push_error_P(c, chk.code, chk.detail); return; }
    bb_sched_t *s = c->sched;
    bb_plat_lock();
    s->pending = *t;
    if (s->running) s->pending_dirty = 1;
    bb_plat_unlock();
}

static uint8_t parse_bool(const char *p, int64_t *v)
{
    if (is_word(p, "ON", "ON") || !strcmp(p, "1")) { *v = 1; return 1; }
    if (is_word(p, "OFF", "OFF") || !strcmp(p, "0")) { *v = 0; return 1; }
    return 0;
}

static uint8_t numeric_type(uint8_t type)
{
    return type == BB_T_FREQUENCY || type == BB_T_TIME || type == BB_T_FRACTION || type == BB_T_COUNT;
}

/* MIN|MAX|DEF of a numeric command, or 0 when `p` is none of them */
static uint8_t keyword_value(bb_cmd_t *c, uint8_t id, const char *p, int64_t *v)
{
    if (is_word(p, "MIN", "MINIMUM")) { *v = bb_pgm_i32(&bb_cmds[id].min); return 1; }
    if (is_word(p, "MAX", "MAXIMUM")) { *v = bb_pgm_i32(&bb_cmds[id].max); return 1; }
    if (is_word(p, "DEF", "DEFAULT")) {
        bb_settings_t d;
        bb_settings_default(&d);
        *v = (id == BB_CMD_ESE || id == BB_CMD_SRE) ? 0 : get_setting(c, &d, id);
        return 1;
    }
    return 0;
}

static uint8_t stb(const bb_cmd_t *c)
{
    uint8_t b = (uint8_t)((c->nerr ? BB_STB_EAV : 0) | ((c->esr & c->ese) ? BB_STB_ESB : 0));
    if (b & c->sre) b |= BB_STB_MSS;
    return b;
}

/* A query's response into r; 0 if it failed (error queued, no response). */
static uint8_t do_query(bb_cmd_t *c, uint8_t id, uint8_t type, const char *param, char *r)
{
    bb_sched_t *s = c->sched;
    char num[24];
    bb_settings_t t;
    bb_plat_lock();
    t = s->pending;
    uint8_t running = s->running;
    bb_plat_unlock();
    r[0] = 0;
    if (*param) {
        int64_t v;
        if (bb_pgm_u8(&bb_cmds[id].kind) == (BB_KIND_SET | BB_KIND_QUERY) && numeric_type(type) &&
            keyword_value(c, id, param, &v)) {
            cat(r, format_value(num, type, v));
            return 1;
        }
        fail_cmd(c, BB_E_PARAMETER_NOT_ALLOWED, id, BB_PSTR("? MIN|MAX|DEF only"));
        return 0;
    }
    switch (id) {
    case BB_CMD_IDN: cat(r, BB_IDN); break;
    case BB_CMD_OPC: bb_plat_wait_opc(); cat(r, "1"); break;
    case BB_CMD_ESR: cat(r, bb_format_fixed(num, c->esr, 0)); c->esr = 0; break;
    case BB_CMD_STB: cat(r, bb_format_fixed(num, stb(c), 0)); break;
    case BB_CMD_TST: {
        uint8_t v = bb_plat_selftest();
        if (bb_settings_validate(&t).code) v |= 2;
        cat(r, bb_format_fixed(num, v, 0));
        break;
    }
    case BB_CMD_SYST_ERR: case BB_CMD_SYST_ERR_NEXT:
        if (!c->nerr) { format_entry(r, 0, 0); break; }
        format_entry(r, c->err[0].code, c->err[0].detail);
        memmove(&c->err[0], &c->err[1], sizeof(bb_err_t) * (BB_ERROR_QUEUE - 1));
        c->nerr--;
        break;
    case BB_CMD_SYST_VERS: cat(r, BB_SCPI_VERSION); break;
    case BB_CMD_SYST_PROT: r = cat(r, bb_format_fixed(num, BB_PROTO_VERSION, 0)); r = cat(r, ","); cat(r, BB_SPEC_HASH); break;
    case BB_CMD_SYST_LINE: cat(r, bb_format_fixed(num, c->line_no, 0)); break;
    case BB_CMD_SYST_COMM_SER_PACE: cat(r, c->pace ? "XON" : "NONE"); break;
    case BB_CMD_SYST_EVEN: cat(r, c->events ? "1" : "0"); break;
    case BB_CMD_SYST_TIME: { uint32_t now; bb_plat_lock(); now = bb_plat_now(); bb_plat_unlock(); cat(r, bb_format_ticks(num, now)); break; }
    case BB_CMD_TRIG_STAT: cat(r, running ? "1" : "0"); break;
    case BB_CMD_SYNC_STAT: { uint8_t f; bb_plat_lock(); f = s->flash_active || s->flash_req; bb_plat_unlock(); cat(r, f ? "1" : "0"); break; }
    case BB_CMD_TRIG_COUN: case BB_CMD_TRIG_TIME: case BB_CMD_TRIG_LAST: {
        uint32_t n, tt;
        bb_plat_lock(); n = s->count; tt = s->last_time; bb_plat_unlock();
        if (id != BB_CMD_TRIG_TIME) { r = cat(r, bb_format_fixed(num, n, 0)); if (id == BB_CMD_TRIG_LAST) r = cat(r, ","); }
        if (id != BB_CMD_TRIG_COUN) cat(r, bb_format_ticks(num, tt));
        break;
    }
    case BB_CMD_SYNC_PATT:
        for (uint8_t i = 0; i < t.sync_len; i++) *r++ = (char)('0' + ((t.sync_bits >> i) & 1));
        *r = 0;
        break;
    default:
        cat(r, format_value(num, type, get_setting(c, &t, id)));
        break;
    }
    return 1;
}

static void do_set(bb_cmd_t *c, uint8_t id, uint8_t type, char *param)
{
    bb_sched_t *s = c->sched;
    bb_settings_t t;
    bb_plat_lock();
    t = s->pending;
    uint8_t running = s->running;
    bb_plat_unlock();

    switch (id) {
    case BB_CMD_RST:
        bb_plat_lock();
        if (s->running) s->stop_req = 1;
        bb_settings_default(&s->pending);
        if (s->running) s->pending_dirty = 1;
        s->flash_req = 0;
        bb_plat_unlock();
        c->events = 0;
        c->opc_armed = 0;
        return;
    case BB_CMD_CLS: c->nerr = 0; c->esr = 0; c->opc_armed = 0; return;
    case BB_CMD_OPC: c->opc_armed = 1; bb_cmd_poll(c); return;
    case BB_CMD_WAI: bb_plat_wait_opc(); return;
    case BB_CMD_SYST_SAVE: {
        int16_t e = bb_plat_save(&t);
        if (e) push_error_P(c, e, BB_PSTR("EEPROM write"));
        return;
    }
    case BB_CMD_TRIG_STAR:
        if (running) { fail_cmd(c, BB_E_INIT_IGNORED, id, BB_PSTR("already running")); return; }
        bb_plat_start();
        return;
    case BB_CMD_TRIG_STOP:
        bb_plat_lock();
        if (s->running) s->stop_req = 1;
        bb_plat_unlock();
        return;
    case BB_CMD_SYNC_FLAS: {
        uint8_t b;
        bb_plat_lock();
        b = s->flash_active || s->flash_req;
        if (s->running && !b) s->flash_req = 1;
        bb_plat_unlock();
        if (!running) fail_cmd(c, BB_E_EXECUTION_ERROR, id, BB_PSTR("trigger not running"));
        else if (b) fail_cmd(c, BB_E_EXECUTION_ERROR, id, BB_PSTR("flash already playing"));
        return;
    }
    default: break;
    }

    /* commands with a parameter */
    int64_t v = 0;
    if (type == BB_T_PACE) {
        if (is_word(param, "XON", "XON")) c->pace = 1;
        else if (is_word(param, "NONE", "NONE")) c->pace = 0;
        else fail_cmd(c, BB_E_ILLEGAL_PARAMETER_VALUE, id, BB_PSTR("XON|NONE"));
        return;
    }
    if (type == BB_T_BOOL) {
        if (!parse_bool(param, &v)) { fail_cmd(c, BB_E_ILLEGAL_PARAMETER_VALUE, id, BB_PSTR("ON|OFF|1|0")); return; }
        if (id == BB_CMD_SYST_EVEN) { c->events = (uint8_t)v; return; }
        set_setting(&t, id, v);
        apply(c, id, &t);
        return;
    }
    if (type == BB_T_BITS) {
        char *p = param;
        uint8_t n = 0;
        uint32_t bits = 0;
        uint8_t quoted = (*p == '"' || *p == '\'');
        char q = *p;
        if (quoted) p++;
        for (; *p && !(quoted && *p == q); p++, n++) {
            if (*p != '0' && *p != '1') { fail_cmd(c, BB_E_ILLEGAL_PARAMETER_VALUE, id, BB_PSTR("0|1 bits")); return; }
            if (n >= 32) { fail_cmd(c, BB_E_DATA_OUT_OF_RANGE, id, BB_PSTR("1..32 bits")); return; }
            if (*p == '1') bits |= 1UL << n;
        }
        if (quoted && (*p != q || p[1])) { fail_cmd(c, BB_E_SYNTAX_ERROR, id, BB_PSTR("string")); return; }
        if (n < 1) { fail_cmd(c, BB_E_DATA_OUT_OF_RANGE, id, BB_PSTR("1..32 bits")); return; }
        t.sync_bits = bits;
        t.sync_len = n;
        apply(c, id, &t);
        return;
    }
    int32_t lo = bb_pgm_i32(&bb_cmds[id].min), hi = bb_pgm_i32(&bb_cmds[id].max);
    if (!keyword_value(c, id, param, &v)) {
        uint8_t unit, mul;
        int8_t e;
        type_scale(type, &unit, &mul, &e);
        if ((*param < '0' || *param > '9') && *param != '.' && *param != '+' && *param != '-') {
            fail_cmd(c, BB_E_DATA_TYPE_ERROR, id, BB_PSTR("number expected"));
            return;
        }
        int code = bb_parse_number(param, unit, mul, e, type == BB_T_COUNT, &v);
        if (code == BB_E_DATA_OUT_OF_RANGE) v = (int64_t)hi + 1;
        else if (code) { fail_cmd(c, (int16_t)code, id, 0); return; }
    }
    if (v < lo || v > hi) { char d[48]; range_detail(d, id); d[BB_DETAIL_MAX - 1] = 0; bb_cmd_push_error(c, BB_E_DATA_OUT_OF_RANGE, d); return; }
    if (id == BB_CMD_ESE) { c->ese = (uint8_t)v; return; }
    if (id == BB_CMD_SRE) { c->sre = (uint8_t)v; return; }
    set_setting(&t, id, v);
    apply(c, id, &t);
}

static char *trim(char *p)
{
    while (*p == ' ' || *p == '\t') p++;
    char *end = p + strlen(p);
    while (end > p && (end[-1] == ' ' || end[-1] == '\t')) *--end = 0;
    return p;
}

/* One program message unit; `path` is the compound-command path, updated. Response into r: 1, else 0. */
static uint8_t exec_unit(bb_cmd_t *c, char *u, char *path, char *r)
{
    u = trim(u);
    char *h = u;
    uint8_t hn = 0, query = 0;
    while (h[hn] && h[hn] != ' ' && h[hn] != '\t') {
        char ch = h[hn];
        uint8_t ok = (ch >= 'A' && ch <= 'Z') || (ch >= 'a' && ch <= 'z') || (ch >= '0' && ch <= '9') ||
                     ch == ':' || ch == '*' || ch == '?';
        if (!ok || hn >= HDR_MAX - 1) {
            char d[BB_DETAIL_MAX];
            uint8_t n = hn < BB_DETAIL_MAX - 8 ? hn : BB_DETAIL_MAX - 8;
            memcpy(d, "header ", 7);
            memcpy(d + 7, h, n);
            d[7 + n] = 0;
            for (uint8_t i = 7; d[i]; i++) if ((uint8_t)d[i] < 0x20 || (uint8_t)d[i] > 0x7e || d[i] == '"') d[i] = '.';
            bb_cmd_push_error(c, BB_E_SYNTAX_ERROR, d);
            return 0;
        }
        hn++;
    }
    char *param = h + hn;
    while (*param == ' ' || *param == '\t') param++;
    if (hn && h[hn - 1] == '?') { query = 1; hn--; }

    uint8_t id = BB_CMD_COUNT;
    char full[PATH_MAX + HDR_MAX];
    uint8_t fn = 0;
    if (h[0] != '*' && h[0] != ':' && path[0]) {          /* relative to the previous command's path */
        uint8_t pl = (uint8_t)strlen(path);
        memcpy(full, path, pl);
        memcpy(full + pl, h, hn);
        fn = (uint8_t)(pl + hn);
        id = find_header(full, fn);
    }
    if (id == BB_CMD_COUNT) {
        memcpy(full, h, hn);
        fn = hn;
        id = find_header(full, fn);
    }
    if (id == BB_CMD_COUNT) {
        char d[BB_DETAIL_MAX];
        uint8_t n = hn < BB_DETAIL_MAX - 2 ? hn : BB_DETAIL_MAX - 2;
        memcpy(d, h, n);
        d[n] = query ? '?' : 0;
        d[n + 1] = 0;
        bb_cmd_push_error(c, BB_E_UNDEFINED_HEADER, d);
        return 0;
    }
    if (h[0] != '*') {                                    /* path = the header's nodes but the last */
        full[fn] = 0;
        char *f = full[0] == ':' ? full + 1 : full;
        char *last = strrchr(f, ':');
        uint8_t pl = last ? (uint8_t)(last - f + 1) : 0;
        if (pl >= PATH_MAX) pl = 0;
        memcpy(path, f, pl);
        path[pl] = 0;
    }
    uint8_t kind = bb_pgm_u8(&bb_cmds[id].kind), type = bb_pgm_u8(&bb_cmds[id].type);
    if (!(kind & (query ? BB_KIND_QUERY : BB_KIND_SET))) {
        fail_cmd(c, BB_E_UNDEFINED_HEADER, id, query ? "has no query" : "query only");
        return 0;
    }
    if (query) return do_query(c, id, type, param, r);
    if (type == BB_T_NONE && *param) { fail_cmd(c, BB_E_PARAMETER_NOT_ALLOWED, id, 0); return 0; }
    if (type != BB_T_NONE && !*param) { fail_cmd(c, BB_E_MISSING_PARAMETER, id, 0); return 0; }
    do_set(c, id, type, param);
    return 0;
}

uint8_t bb_cmd_line(bb_cmd_t *c, char *line)
{
    char path[PATH_MAX], r[BB_UNIT_REPLY_MAX];
    uint8_t n = 0;
    path[0] = 0;
    line = trim(line);
    if (!*line) return 0;
    for (char *u = line; u;) {
        char *p = u, q = 0;
        for (; *p; p++) {                                  /* the next ';' outside a string */
            if (q) { if (*p == q) q = 0; }
            else if (*p == '"' || *p == '\'') q = *p;
            else if (*p == ';') break;
        }
        char *next = *p ? p + 1 : 0;
        *p = 0;
        char *t = trim(u);
        if (!*t) {
            if (next || u == line) push_error_P(c, BB_E_SYNTAX_ERROR, BB_PSTR("empty command"));
        } else if (exec_unit(c, t, path, r)) {
            if (n++) bb_plat_write(";");
            bb_plat_write(r);
        }
        u = next;
    }
    if (n) bb_plat_write("\n");
    return n;
}
