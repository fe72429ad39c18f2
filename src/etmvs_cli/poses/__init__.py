"""The pose front end: photos or known poses -> the posed-images model -> an MVSNet scene.

``images`` (the photo folder) -> ``pairs`` (which pairs to match) -> ``features`` (extraction and
matching) -> ``mapping`` (the mappers, model merging) -> ``sfm`` (the run, undistortion) ->
``model`` (the posed-images model every source gives; ``known`` imports one) -> ``scene_writer``
(the MVSNet layout).
"""
