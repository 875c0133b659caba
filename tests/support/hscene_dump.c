/* What include/hscene.h's reader makes of each file named on standard input, one line per file,
 * for tests/test_c_reader.py to compare with Python's runtime.open.
 *
 * A refused file prints its code's name (hscene_error_name: the runtime.checks.SceneCode value).
 * An opened one prints "OK", the header's flags and size, then per section its count and the
 * CRC-32 of count * sizeof(record) bytes from its typed pointer (so a wrong pointer, count or
 * record size shows), then sums and CRCs read through struct fields (so a wrong field offset
 * shows, beyond the header's static assertions).
 */
#define HSCENE_IMPLEMENTATION
#include "hscene.h"

#include <stdio.h>
#include <string.h>

#define SECTION(f, ptr, n) \
    printf(" %zu:%08x", (size_t)(n), (unsigned)hscene_crc32(0, (f).ptr, (n) * sizeof *(f).ptr))

static void dump(const hscene_file *f)
{
    unsigned long long mesh_sum = 0, inst_sum = 0, group_sum = 0, tlas_sum = 0, mat_sum = 0;
    uint32_t uv1_crc = 0, translation_crc = 0, name_crc = 0;
    size_t k;
    printf("OK %u %llu", (unsigned)f->header->flags, (unsigned long long)f->header->file_size);
    SECTION(*f, vertices, f->vertex_count);
    SECTION(*f, indices, f->index_count);
    SECTION(*f, meshes, f->mesh_count);
    SECTION(*f, instances, f->instance_count);
    SECTION(*f, groups, f->group_count);
    SECTION(*f, geometries, f->geometry_count);
    SECTION(*f, tlas_instances, f->tlas_instance_count);
    SECTION(*f, materials, f->material_count);
    SECTION(*f, metadata, f->metadata_size);
    for (k = 0; k < f->vertex_count; k++)
        uv1_crc = hscene_crc32(uv1_crc, f->vertices[k].uv1, sizeof f->vertices[k].uv1);
    for (k = 0; k < f->mesh_count; k++)
        mesh_sum += f->meshes[k].vertex_count + 3ull * f->meshes[k].material_id
                    + 5ull * f->meshes[k].group_id + 7ull * f->meshes[k].primitive
                    + 11ull * f->meshes[k].flags;
    for (k = 0; k < f->instance_count; k++)
        inst_sum += f->instances[k].mesh_id + 3ull * f->instances[k].material_id;
    for (k = 0; k < f->group_count; k++)
        group_sum += f->groups[k].triangle_count + 3ull * f->groups[k].first_geometry;
    for (k = 0; k < f->tlas_instance_count; k++) {
        const hscene_tlas_instance *t = &f->tlas_instances[k];
        float translation[3];
        translation[0] = t->transform[0][3];
        translation[1] = t->transform[1][3];
        translation[2] = t->transform[2][3];
        translation_crc = hscene_crc32(translation_crc, translation, sizeof translation);
        tlas_sum += hscene_tlas_custom_index(t) + 3ull * hscene_tlas_mask(t)
                    + 5ull * hscene_tlas_flags(t) + 7ull * t->group_id;
    }
    for (k = 0; k < f->material_count; k++) {
        mat_sum += f->materials[k].alpha_mode + 3ull * f->materials[k].double_sided
                   + 5ull * (unsigned)(f->materials[k].normal_texcoord + 1);
        name_crc = hscene_crc32(name_crc, f->materials[k].name, HSCENE_MATERIAL_NAME_BYTES);
    }
    printf(" | %08x %llu %llu %llu %08x %llu %llu %08x\n", (unsigned)uv1_crc, mesh_sum, inst_sum,
           group_sum, (unsigned)translation_crc, tlas_sum, mat_sum, (unsigned)name_crc);
}

int main(void)
{
    char path[4096];
    while (fgets(path, sizeof path, stdin)) {
        hscene_file f;
        int rc;
        path[strcspn(path, "\n")] = '\0';
        rc = hscene_open(path, &f);
        if (rc == HSCENE_OK) {
            dump(&f);
            hscene_close(&f);
        } else {
            printf("%s\n", hscene_error_name(rc));
        }
    }
    return 0;
}
