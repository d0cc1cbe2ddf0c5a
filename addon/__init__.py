"""The Blender-facing layer: conversion, jobs, settings, preferences and panels (imports bpy)."""
from . import panels, preferences, properties


def register():
    preferences.register()
    properties.register()
    panels.register()


def unregister():
    panels.unregister()
    properties.unregister()
    preferences.unregister()
