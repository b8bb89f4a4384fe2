/*
 * CRC-32 (IEEE 802.3, reflected, polynomial 0xEDB88320) of a byte buffer: the model
 * file's checksum (docs/model-format.md). Shared by greedygp_rt.c and
 * greedygp_rt_online.c; the table lives on the stack, so there is no shared mutable state.
 */
#ifndef GGRT_CRC32_H
#define GGRT_CRC32_H

#include <stddef.h>
#include <stdint.h>

static inline uint32_t ggrt_crc32(const unsigned char *p, size_t n) {
    uint32_t table[256];
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t c = i;
        for (int bit = 0; bit < 8; bit++) c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        table[i] = c;
    }
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) crc = table[(crc ^ p[i]) & 0xFFu] ^ (crc >> 8);
    return crc ^ 0xFFFFFFFFu;
}

#endif
