"""Making priors: behaviour cloning of a controller, exporting a trained policy, demonstrations; the
shipped prior files live here too.
"""
