"""Removing or replacing the Exact Key Lights material gives the object its lights back (issue 15, item 6).

The key-light material excludes its object from the modeled lights (light linking). Before this, an object
whose BTF material was swapped for a Principled one stayed excluded from the sun (0.313 against 0.719 in the
artist's report): here the swap by hand (the depsgraph handler), ``nbtf.remove_material`` and a closure
rebuild each restore exactly the state before the build, in our own receiver collection and in the user's.
"""

from __future__ import annotations

import bpy_scene as bs
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]


def principled(name="Plain", color=(0.6, 0.6, 0.6)):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:   # Blender < 5
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*color, 1.0)
    return mat


def excluded(light, obj) -> bool:
    coll = light.light_linking.receiver_collection
    if coll is None or obj.name not in coll.objects:
        return False
    return coll.collection_objects[list(coll.objects).index(obj)].light_linking.link_state == "EXCLUDE"


def key_scene(material):
    addon_env.register()
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, (0.3, 0.2, 1.0), strength=3.0)
    material.build_material(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=2), plane, mode="key_lights")
    assert excluded(sun, plane)
    return scene, plane, sun


def test_swapping_the_material_by_hand_restores_the_light(material, tmp_path):
    scene, plane, sun = key_scene(material)
    plane.material_slots[0].material = principled()
    bpy.context.view_layer.update()     # the depsgraph update the handler listens to
    assert not excluded(sun, plane)
    assert material.LINK_RECORD not in plane
    assert not [c for c in bpy.data.collections if c.name.startswith(material.RECEIVER_PREFIX)]
    swapped = bs.render_rgb(scene, tmp_path, "swapped")

    scene, plane, _ = bs.reset_scene(8)   # the same scene that never had a BTF material
    bs.add_sun(scene, (0.3, 0.2, 1.0), strength=3.0)
    plane.data.materials.append(principled())
    plain = bs.render_rgb(scene, tmp_path, "plain")
    assert plain.mean() > 0.1
    np.testing.assert_allclose(swapped, plain, rtol=1e-5, atol=1e-6)


def test_an_other_key_light_slot_keeps_the_exclusion(material):
    _scene, plane, sun = key_scene(material)
    plane.data.materials.append(plane.material_slots[0].material)   # a second slot, the same BTF material
    plane.material_slots[0].material = principled()
    bpy.context.view_layer.update()
    assert excluded(sun, plane)     # slot 1 still needs it


@pytest.mark.parametrize("before", ["ABSENT", "INCLUDE"])
def test_the_users_receiver_collection_is_left_as_found(material, before):
    addon_env.register()
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, (0.0, 0.0, 1.0))
    bpy.ops.mesh.primitive_cube_add(location=(3, 0, 0))
    other = bpy.context.active_object
    users = bpy.data.collections.new("My receivers")
    users.objects.link(other)
    if before == "INCLUDE":
        users.objects.link(plane)
    sun.light_linking.receiver_collection = users
    material.build_material(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=2), plane, mode="key_lights")
    assert excluded(sun, plane)
    material.build_material(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=2), plane, mode="key_lights")
    assert plane[material.LINK_RECORD][sun.name] == before     # a rebuild does not record its own exclusion

    plane.material_slots[0].material = principled()
    bpy.context.view_layer.update()
    assert sun.light_linking.receiver_collection == users
    assert other.name in users.objects
    if before == "ABSENT":
        assert plane.name not in users.objects
    else:
        assert users.collection_objects[list(users.objects).index(plane)].light_linking.link_state == "INCLUDE"


def test_remove_material_operator(material, tmp_path):
    scene, plane, sun = key_scene(material)
    btf = plane.active_material
    with bpy.context.temp_override(object=plane, active_object=plane):
        assert bpy.ops.nbtf.remove_material.poll()
        assert bpy.ops.nbtf.remove_material(replace=True) == {"FINISHED"}
        assert not bpy.ops.nbtf.remove_material.poll()    # a Principled material: nothing to remove
    assert plane.active_material != btf and plane.active_material.name == f"{btf.name} Principled"
    assert not excluded(sun, plane)
    assert bs.render_rgb(scene, tmp_path, "removed").mean() > 0.05


def test_a_closure_rebuild_releases_the_users_collection_too(material):
    from lobe_assets import with_lobes

    addon_env.register()
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, (0.0, 0.0, 1.0))
    users = bpy.data.collections.new("My receivers")
    sun.light_linking.receiver_collection = users
    asset = with_lobes(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=3), bs.load("trainer.core.lobes"), seed=3)
    material.build_material(asset, plane, mode="key_lights")
    assert excluded(sun, plane)
    material.build_material(asset, plane, mode=material.CLOSURE_MODE)
    assert plane.name not in users.objects and material.LINK_RECORD not in plane
